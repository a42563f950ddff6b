# Paper Fig. 6: fuel and air closed-loop responses tuned to match, drawn as fuel x 14.7 against air, at
# the paper's operating point 0.068 kg/s fuel (5.2308 L/min at 0.78 kg/L) and 1 kg/s air. The rig
# starts settled at half load (2.6154 L/min, 0.5 kg/s) so the AFR is defined throughout; both setpoints
# step together at t = 10 s. Acceptance: each channel meets its single-channel step limits (issue 3:
# fuel overshoot <= 1 %, air overshoot <= 1 % and settling <= 30 s) and the mixture is never rich.
figure: "Fig. 6"
title: "fuel x 14.7 and air closed-loop responses to 0.068 kg/s / 1 kg/s"
duration_s: 100
seed: 6
initial: {fuel_lpm: 2.6154, air_kg_s: 0.5}
setpoints:
  - {t_s: 0, fuel_lpm: 2.6154, air_kg_s: 0.5, afr: 14.7}
  - {t_s: 10, fuel_lpm: 5.2308, air_kg_s: 1.0}
metrics: {coordination: true}
plot: {layout: coordination}
checks:
  - {metric: fuel.overshoot_pct, max: 1.0}
  - {metric: air.overshoot_pct, max: 1.0}
  - {metric: air.settling_time_s, max: 30.0}
  - {metric: coordination.rich_time_s, max: 0.0}

# Paper Fig. 6: fuel and air closed-loop responses tuned to match, drawn as fuel x 14.7 against air, at
# the paper's operating point 0.068 kg/s fuel (5.230769 L/min at 0.78 kg/L) and 1 kg/s air. The rig
# starts settled at 65 % load (3.4 L/min, 0.65 kg/s, AFR 14.7) so the AFR is defined throughout, and
# both setpoints step together at t = 10 s by as much as the daemon lets an operator change them at
# once (fuel +1.83 of at most 2 L/min, air +0.35 of at most 0.5 kg/s). Issue 3 sets no limits for
# Fig. 6; the checks take the single-channel step limits (fuel and air overshoot <= 1 %, air settling
# <= 30 s: the paper claims no overshoot on either channel) and the house rule: the mixture is never
# rich (actual AFR never below the envelope's afr_min).
figure: "Fig. 6"
title: "fuel x 14.7 and air closed-loop responses to 0.068 kg/s / 1 kg/s"
duration_s: 100
seed: 6
# The paper's Figs 3-8 are noise-free Matlab simulations: exact flowmeter readings (no noise, no quantisation).
plant: {sensors.noise: false, sensors.fuel_quantum_lpm: 0.0, sensors.air_quantum_kg_s: 0.0}
# The paper's figures are simulations of a controller that knows its plant: they run as after
# `shsts-rt identify --apply` on this rig, i.e. with the envelope's model uncertainty narrowed to what
# identification leaves (gain +-5 %, dead time exact). The default, unidentified configuration (gain
# 0.7-1.5 x, dead time +-1 s) is held to the robustness scenarios (hil/scenarios/robustness/).
control: {envelope.fuel_gain_factors: [0.95, 1.05], envelope.air_gain_factors: [0.95, 1.05],
          envelope.fuel_delay_margin_s: 0.0, envelope.air_delay_margin_s: 0.0}
initial: {fuel_lpm: 3.4, air_kg_s: 0.65}
setpoints:
  - {t_s: 0, fuel_lpm: 3.4, air_kg_s: 0.65, afr: 14.7}
  - {t_s: 10, fuel_lpm: 5.230769, air_kg_s: 1.0}
metrics: {coordination: true}
plot: {layout: coordination}
checks:
  - {metric: fuel.overshoot_pct, max: 1.0}
  - {metric: air.overshoot_pct, max: 1.0}
  - {metric: air.settling_time_s, max: 30.0}
  - {metric: coordination.rich_time_s, max: 0.0}

# Paper Fig. 10 (experiment): fuel flow settled at 1 L/min, step to 1.5 L/min; no overshoot and an
# absolute accuracy of +-0.01 L/min. Sensor noise and quantisation on (config/plant.yaml sensors).
# Acceptance: issue 3's fuel step limits (overshoot <= 1 %, 2 % settling <= 20 s, |sse| <= 0.01 L/min)
# and the paper's +-0.01 L/min band over the last 20 s.
figure: "Fig. 10"
title: "experiment: fuel flow step 1 -> 1.5 L/min, with sensor noise"
duration_s: 100
seed: 10
initial: {fuel_lpm: 1.0, air_kg_s: 1.0}
setpoints:
  - {t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}
  - {t_s: 10, fuel_lpm: 1.5}
plant: {sensors.noise: true}
plot: {layout: flows, channels: [fuel]}
checks:
  - {metric: fuel.overshoot_pct, max: 1.0}
  - {metric: fuel.settling_time_s, max: 20.0}
  - {metric: fuel.steady_state_error, min: -0.01, max: 0.01}
  - {metric: fuel.steady_state_band, max: 0.01}

# Paper Fig. 11 (experiment): air flow settled at 0.8 kg/s, step to 1.0 kg/s; no overshoot and an
# accuracy of +-2.5 g/s. Sensor noise on. Acceptance (issue 3): overshoot <= 1 %, 2 % settling <= 30 s,
# inside +-2.5 g/s over the last 20 s. The fuel is held at 1 L/min (AFR 61 -> 77, lean throughout).
figure: "Fig. 11"
title: "experiment: air flow step 0.8 -> 1.0 kg/s, with sensor noise"
duration_s: 100
seed: 11
# The paper's figures are simulations of a controller that knows its plant: they run as after
# `shsts-rt identify --apply` on this rig, i.e. with the envelope's model uncertainty narrowed to what
# identification leaves (gain +-5 %, dead time exact). The default, unidentified configuration (gain
# 0.7-1.5 x, dead time +-1 s) is held to the robustness scenarios (hil/scenarios/robustness/).
control: {envelope.fuel_gain_factors: [0.95, 1.05], envelope.air_gain_factors: [0.95, 1.05],
          envelope.fuel_delay_margin_s: 0.0, envelope.air_delay_margin_s: 0.0}
initial: {fuel_lpm: 1.0, air_kg_s: 0.8}
setpoints:
  - {t_s: 0, fuel_lpm: 1.0, air_kg_s: 0.8, afr: 14.7}
  - {t_s: 10, air_kg_s: 1.0}
plant: {sensors.noise: true}   # the experiment: flowmeter noise and quantisation (config/plant.yaml)
metrics: {step_signal: noise_free_reading}   # overshoot/settling without the noise; band and sse on the raw reading
plot: {layout: flows, channels: [air]}
checks:
  - {metric: air.overshoot_pct, max: 1.0}
  - {metric: air.settling_time_s, max: 30.0}
  - {metric: air.steady_state_band, max: 0.0025}

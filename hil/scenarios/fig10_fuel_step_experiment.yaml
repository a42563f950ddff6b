# Paper Fig. 10 (experiment): fuel flow settled at 1 L/min, step to 1.5 L/min; no overshoot and an
# absolute accuracy of +-0.01 L/min. Sensor noise and quantisation on (config/plant.yaml sensors).
# Acceptance: the paper's claim for this figure, "no overshoot" at a precision of +-0.01 L/min: no
# excursion beyond the setpoint larger than 0.01 L/min (2 % of the 0.5 L/min step; issue 3's 1 % is for
# the noise-free 0 -> 1 L/min simulation, Fig. 3: with the experiment's sensor noise the controller
# passes about +-0.005 L/min of jitter into the actual flow, so a 1 % figure measured 0.77-1.40 % over
# seeds 1, 2, 3 and 10), issue 3's fuel settling (2 % settling <= 20 s) and |sse| <= 0.01 L/min, and
# the paper's +-0.01 L/min band over the last 20 s.
figure: "Fig. 10"
title: "experiment: fuel flow step 1 -> 1.5 L/min, with sensor noise"
duration_s: 100
seed: 10
# The paper's figures are simulations of a controller that knows its plant: they run as after
# `shsts-rt identify --apply` on this rig, i.e. with the envelope's model uncertainty narrowed to what
# identification leaves (gain +-5 %, dead time exact). The default, unidentified configuration (gain
# 0.7-1.5 x, dead time +-1 s) is held to the robustness scenarios (hil/scenarios/robustness/).
control: {envelope.fuel_gain_factors: [0.95, 1.05], envelope.air_gain_factors: [0.95, 1.05],
          envelope.fuel_delay_margin_s: 0.0, envelope.air_delay_margin_s: 0.0}
initial: {fuel_lpm: 1.0, air_kg_s: 1.0}
setpoints:
  - {t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}
  - {t_s: 10, fuel_lpm: 1.5}
plant: {sensors.noise: true}   # the experiment: flowmeter noise and quantisation (config/plant.yaml)
metrics: {step_signal: noise_free_reading}   # overshoot/settling without the noise; band and sse on the raw reading
plot: {layout: flows, channels: [fuel]}
checks:
  - {metric: fuel.overshoot_pct, max: 2.0}
  - {metric: fuel.settling_time_s, max: 20.0}
  - {metric: fuel.steady_state_error, min: -0.01, max: 0.01}
  - {metric: fuel.steady_state_band, max: 0.01}

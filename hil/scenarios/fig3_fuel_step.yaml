# Paper Fig. 3: fuel flow step 0 -> 1 L/min, with and without the Levinson predictor (without: overshoot).
# Single-channel test: the air is held at 1.0 kg/s so the cross-limiting envelope never restricts the
# fuel (1 L/min with 1 kg/s is AFR 77, lean); acceptance limits from issue 3.
figure: "Fig. 3"
title: "fuel flow step 0 -> 1 L/min, with and without predictor"
duration_s: 100
seed: 3
# The paper's Figs 3-8 are noise-free Matlab simulations: exact flowmeter readings (no noise, no quantisation).
plant: {sensors.noise: false, sensors.fuel_quantum_lpm: 0.0, sensors.air_quantum_kg_s: 0.0}
# The paper's figures are simulations of a controller that knows its plant: they run as after
# `shsts-rt identify --apply` on this rig, i.e. with the envelope's model uncertainty narrowed to what
# identification leaves (gain +-5 %, dead time exact). The default, unidentified configuration (gain
# 0.7-1.5 x, dead time +-1 s) is held to the robustness scenarios (hil/scenarios/robustness/).
control: {envelope.fuel_gain_factors: [0.95, 1.05], envelope.air_gain_factors: [0.95, 1.05],
          envelope.fuel_delay_margin_s: 0.0, envelope.air_delay_margin_s: 0.0}
initial: {fuel_lpm: 0.0, air_kg_s: 1.0}
setpoints:
  - {t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}
runs:
  - {name: main, label: "with predictor"}
  - {name: nopred, label: "without predictor", controller: nsmpc_nopred}
plot: {layout: flows, channels: [fuel]}
checks:
  - {metric: fuel.overshoot_pct, max: 1.0}
  - {metric: fuel.settling_time_s, max: 20.0}
  - {metric: fuel.steady_state_error, min: -0.01, max: 0.01}
  - {metric: fuel.iae_over_bound, max: 2.0}

# Paper Fig. 5: the fuel step to 1 L/min, then a +0.1 V and a -0.1 V input-voltage disturbance on the
# frequency-inverter input from t = 50 s (0.1 V is about 0.155 L/min, 15 % of the setpoint, at the
# plant's 1.55 L/min per V). Acceptance (issue 3): back inside +-2 % of the setpoint within 20 s.
figure: "Fig. 5"
title: "fuel flow at 1 L/min, +0.1 V / -0.1 V input disturbance at 50 s"
duration_s: 100
seed: 5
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
  - {name: plus, label: "+0.1 V at 50 s", disturbances: [{channel: fuel, t_s: 50, offset_v: 0.1}]}
  - {name: minus, label: "-0.1 V at 50 s", disturbances: [{channel: fuel, t_s: 50, offset_v: -0.1}]}
plot: {layout: flows, channels: [fuel]}
checks:
  - {metric: fuel.disturbance_recovery_s, run: plus, max: 20.0}
  - {metric: fuel.disturbance_recovery_s, run: minus, max: 20.0}

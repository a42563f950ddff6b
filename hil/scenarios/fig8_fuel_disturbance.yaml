# Paper Fig. 8: coordinated control at 0.068 kg/s / 1 kg/s, +0.1 V on the fuel inverter input from
# t = 50 s; the air should follow the fuel. The flowmeter's 3 s delay hides the upset from every
# controller for 3 s, so the first AFR peak cannot be cut (plant-and-control-notes.md §4). Acceptance
# (issue 3): the air follows the fuel deviation in the same direction (follow gain > 0; its size is
# reported: 1 = in proportion, exactly 0 without coordination) and the AFR-error integral is smaller
# than without coordination; the fuel loop back inside +-2 % within 20 s.
figure: "Fig. 8"
title: "coordinated control, +0.1 V disturbance on the fuel subsystem at 50 s"
duration_s: 150
seed: 8
# The paper's Figs 3-8 are noise-free Matlab simulations: exact flowmeter readings (no noise, no quantisation).
plant: {sensors.noise: false, sensors.fuel_quantum_lpm: 0.0, sensors.air_quantum_kg_s: 0.0}
# The paper's figures are simulations of a controller that knows its plant: they run as after
# `shsts-rt identify --apply` on this rig, i.e. with the envelope's model uncertainty narrowed to what
# identification leaves (gain +-5 %, dead time exact). The default, unidentified configuration (gain
# 0.7-1.5 x, dead time +-1 s) is held to the robustness scenarios (hil/scenarios/robustness/).
control: {envelope.fuel_gain_factors: [0.95, 1.05], envelope.air_gain_factors: [0.95, 1.05],
          envelope.fuel_delay_margin_s: 0.0, envelope.air_delay_margin_s: 0.0}
initial: {fuel_lpm: 5.230769, air_kg_s: 1.0}
setpoints:
  - {t_s: 0, fuel_lpm: 5.230769, air_kg_s: 1.0, afr: 14.7}
disturbances:
  - {channel: fuel, t_s: 50, offset_v: 0.1}
runs:
  - {name: coordinated, label: "with coordinator"}
  - {name: uncoordinated, label: "without coordinator", control: {coordinator.enabled: false}}
metrics: {coordination: true}
plot: {layout: coordination}
checks:
  - {metric: coordination.follow_gain_air, run: coordinated, min: 0.0, strict: true}
  - {metric: coordination.ratio_error_iae, run: coordinated,
     max_factor_of: {run: uncoordinated, factor: 1.0}, strict: true}
  - {metric: fuel.disturbance_recovery_s, run: coordinated, max: 20.0}

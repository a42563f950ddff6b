# Paper Fig. 7: coordinated control at 0.068 kg/s fuel (5.230769 L/min) and 1 kg/s air, +0.1 V on the air
# servo-amplifier input from t = 50 s; the fuel should follow the air. The same run without the
# coordinator is the reference. Acceptance (issue 3), ratio from the ACTUAL flows entering the combustor:
# peak AFR error with the coordinator at most half of that without, or the physical floor where half is
# below it (limit_floor: the AFR error at t_d + theta + T = 52 s, reached whatever any controller does,
# because tick 51 reads the air as it was at 50 s and tick 52's command acts from 52 s on; 3.98 % here,
# against half of the uncoordinated NSMPC's 6.65 % = 3.33 %); the air loop back inside +-2 % within
# 30 s; and the paper's claim that the fuel follows the air (follow gain > 0).
figure: "Fig. 7"
title: "coordinated control, +0.1 V disturbance on the air subsystem at 50 s"
duration_s: 150
seed: 7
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
  - {channel: air, t_s: 50, offset_v: 0.1}
runs:
  - {name: coordinated, label: "with coordinator"}
  - {name: uncoordinated, label: "without coordinator", control: {coordinator.enabled: false}}
metrics: {coordination: true}
plot: {layout: coordination}
checks:
  - {metric: coordination.ratio_error_peak_pct, run: coordinated,
     max_factor_of: {run: uncoordinated, factor: 0.5}, limit_floor: coordination.ratio_error_floor_pct}
  - {metric: air.disturbance_recovery_s, run: coordinated, max: 30.0}
  - {metric: coordination.follow_gain_fuel, run: coordinated, min: 0.0, strict: true}

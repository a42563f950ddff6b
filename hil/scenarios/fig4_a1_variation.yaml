# Paper Fig. 4: the Fig. 3 step with the fuel model's a1 changed by +20 % (816) and -20 % (544), the
# controller unchanged. The nominal run is drawn for reference (its limits are checked in fig3).
figure: "Fig. 4"
title: "fuel flow step 0 -> 1 L/min with a1 +20 % and -20 %, controller unchanged"
duration_s: 100
seed: 4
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
  - {name: a1_plus20, label: "a1 +20 % (816)", plant: {fuel.a1_scale: 1.2}}
  - {name: a1_minus20, label: "a1 -20 % (544)", plant: {fuel.a1_scale: 0.8}}
  - {name: nominal, label: "a1 nominal (680)"}
plot: {layout: flows, channels: [fuel]}
checks:
  - {metric: fuel.overshoot_pct, run: a1_plus20, max: 2.0}
  - {metric: fuel.settling_time_s, run: a1_plus20, max: 30.0}
  - {metric: fuel.overshoot_pct, run: a1_minus20, max: 2.0}
  - {metric: fuel.settling_time_s, run: a1_minus20, max: 30.0}

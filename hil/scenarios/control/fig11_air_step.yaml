# The noise-free counterpart of paper Fig. 11 (the experiment is ../fig11_air_step_experiment.yaml): the air
# flow step 0.8 -> 1.0 kg/s and then, as Fig. 5 does for the fuel, a +0.1 V input-voltage disturbance on the
# air servo-amplifier input from t = 50 s (about 0.026 kg/s per second into the integrating channel).
# Single-channel test: the fuel is held at 1 L/min (AFR 61 -> 77, lean throughout; the setpoints are
# not in ratio, so the coordinator stays out). Acceptance (issue 3): overshoot <= 1 %, 2 % settling
# <= 30 s; after the disturbance back inside +-2 % of the setpoint within 30 s.
# Formerly control/report.py's cases air_step (step at 5 s, no fuel, 100 s) and air_dist+0.1V (settled at
# 1 kg/s, no fuel, 150 s): the same measurements with this file's timing (step at 10 s; the disturbance
# 40 s after it, 50 s before the end). The fuel at 1 L/min puts the air floor (fuel x afr_min) at
# 0.18 kg/s, far below the air flows here, so it does not touch the air loop.
# Not a paper bench row (its figure is Fig. 11's experiment): run it with
# `shsts-rt hil run hil/scenarios/control/fig11_air_step.yaml --out DIR [--inprocess]` or
# `shsts-rt hil bench --scenarios hil/scenarios/control --no-robustness --seeds 0 --out DIR`.
figure: "Fig. 11 (simulation)"
title: "air flow step 0.8 -> 1.0 kg/s, then +0.1 V on the servo amplifier at 50 s, noise-free"
duration_s: 100
seed: 11
# The paper's Figs 3-8 are noise-free Matlab simulations: exact flowmeter readings (no noise, no quantisation).
plant: {sensors.noise: false, sensors.fuel_quantum_lpm: 0.0, sensors.air_quantum_kg_s: 0.0}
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
runs:
  - {name: main, label: "step"}
  - {name: plus, label: "+0.1 V at 50 s", disturbances: [{channel: air, t_s: 50, offset_v: 0.1}]}
plot: {layout: flows, channels: [air]}
checks:
  - {metric: air.overshoot_pct, max: 1.0}
  - {metric: air.settling_time_s, max: 30.0}
  - {metric: air.disturbance_recovery_s, run: plus, max: 30.0}

# Ablation of the air channel's law (formerly control/report.py's second ablation table: its air step
# at 5 s with no fuel, its +0.1 V in a separate 150 s case at 1 kg/s). Here one run per variant with
# control/fig11_air_step.yaml's run plus: the step 0.8 -> 1.0 kg/s at 10 s (fuel held at 1 L/min),
# measured until the +0.1 V on the servo-amplifier input at 50 s, then the recovery and the final sse.
figure: "ablation (air law)"
title: "air step 0.8 -> 1.0 kg/s then +0.1 V at 50 s: reference trajectory and predictor variants"
duration_s: 100
seed: 11
plant: {sensors.noise: false, sensors.fuel_quantum_lpm: 0.0, sensors.air_quantum_kg_s: 0.0}
control: {envelope.fuel_gain_factors: [0.95, 1.05], envelope.air_gain_factors: [0.95, 1.05],
          envelope.fuel_delay_margin_s: 0.0, envelope.air_delay_margin_s: 0.0}
initial: {fuel_lpm: 1.0, air_kg_s: 0.8}
setpoints:
  - {t_s: 0, fuel_lpm: 1.0, air_kg_s: 0.8, afr: 14.7}
  - {t_s: 10, air_kg_s: 1.0}
disturbances:
  - {channel: air, t_s: 50, offset_v: 0.1}
runs:
  - {name: default, label: "default (trajectory 6 s, residual trend 1)"}
  - {name: no_trajectory, label: "no reference trajectory", control: {air.ref_tau_s: 0.0}}
  - {name: plain_smith, label: "plain Smith predictor (trend 0)", control: {air.predictor.trend_gain: 0.0}}
  - {name: levinson, label: "Levinson predictor", control: {air.predictor.kind: levinson}}
plot: {layout: flows, channels: [air]}
checks:
  - {metric: air.overshoot_pct, run: default, max: 1.0}
  - {metric: air.settling_time_s, run: default, max: 30.0}
  - {metric: air.disturbance_recovery_s, run: default, max: 30.0}

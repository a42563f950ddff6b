# Ablation of the fuel channel's law (formerly control/report.py's first ablation table; its fuel step
# started at 5 s after 5 s at 0 and its +0.1 V ran in a separate 120 s case settled at 1 L/min). Here
# one run per variant: Fig. 3's step 0 -> 1 L/min from rest at t = 0 (measured until the next event),
# then Fig. 5's +0.1 V on the inverter input at 50 s (recovery into +-2 %). Each run switches one choice
# the paper does not document back; the figures are the bench's (IAE/bound, overshoot, settling, recovery).
# Variants act on NSMPC's law; the baselines run them too (the predictor kinds also change theirs).
figure: "ablation (fuel law)"
title: "fuel step 0 -> 1 L/min then +0.1 V at 50 s: predictor and weight-law variants"
duration_s: 100
seed: 3
plant: {sensors.noise: false, sensors.fuel_quantum_lpm: 0.0, sensors.air_quantum_kg_s: 0.0}
control: {envelope.fuel_gain_factors: [0.95, 1.05], envelope.air_gain_factors: [0.95, 1.05],
          envelope.fuel_delay_margin_s: 0.0, envelope.air_delay_margin_s: 0.0}
initial: {fuel_lpm: 0.0, air_kg_s: 1.0}
setpoints:
  - {t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}
disturbances:
  - {channel: fuel, t_s: 50, offset_v: 0.1}
runs:
  - {name: default, label: "default (model predictor, leak 0.5)"}
  - {name: levinson, label: "Levinson predictor, paper coefficients, d = 5",
     control: {fuel.predictor.kind: levinson}}
  - {name: nopred, label: "no predictor (= nsmpc_nopred)", control: {fuel.predictor.kind: none}}
  - {name: leak0, label: "paper weight law without consolidation (leak 0)", control: {fuel.rbf.leak: 0.0}}
plot: {layout: flows, channels: [fuel]}
checks:
  - {metric: fuel.overshoot_pct, run: default, max: 1.0}
  - {metric: fuel.iae_over_bound, run: default, max: 2.0}
  - {metric: fuel.disturbance_recovery_s, run: default, max: 20.0}

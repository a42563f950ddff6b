# Issue 11 "Must show": a 200-draw Monte Carlo over the robustness ranges with the default configuration.
# Each draw is one plant (uniform in every range at once: the combinations), run on the robustness load
# programme (start from rest, 65 -> 100 % step, ramps, simultaneous rich upsets) with its checks
# (hil/scenarios/robustness/nominal.yaml): actual AFR never below afr_min, no hold / safe entry,
# overshoot <= 5 % and settling <= 40 s on the step, no limit cycle, fuel-flow sigma <= 2 x PI's.
#   shsts-rt hil campaign hil/campaigns/robustness.yaml --out out/campaign --workers 2
name: robustness
title: "issue 11 ranges, default configuration"
scenarios: [robustness/nominal]
controllers: [nsmpc, pi, smith_pi, ratio]
draws: 200
draw_seed: 2026
seeds: [1]
ranges:
  fuel.gain_scale: {low: 0.7, high: 1.5}
  air.gain_scale: {low: 0.7, high: 1.3}
  fuel.a1_scale: {low: 0.7, high: 1.3}
  fuel.delay_s: {low: 2.0, high: 4.0}
  air.delay_s: {low: 1.0, high: 2.0}
  # sensor noise up to 2 x the default (0.003 L/min, 0.8 g/s): one factor on both flowmeters
  noise_scale: {low: 1.0, high: 2.0, scales: [sensors.fuel_sigma_lpm, sensors.air_sigma_kg_s]}
min_pass_rate: {nsmpc: 0.97}

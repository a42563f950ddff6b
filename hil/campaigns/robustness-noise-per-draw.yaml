# The robustness campaign's 200 plants (draw seed 2026) with a noise realisation of their own each
# (seed_per_draw: draw i runs noise seed 100000 + i). robustness.yaml runs every plant with noise seed 1,
# i.e. one noise sequence shared by all 200 draws, so the noise at the rich upset's critical ticks is a
# single sample for the whole campaign (measured: robustness-noise2.yaml, the same plants with seed 2,
# gave PI 27 rich-tick failures against 8 with seed 1). This spec is the independent-noise estimate.
#   shsts-rt hil campaign hil/campaigns/robustness-noise-per-draw.yaml --out out/campaign-per-draw --workers 2
name: robustness-noise-per-draw
title: "issue 11 ranges, default configuration, a noise seed per draw"
scenarios: [robustness/nominal]
controllers: [nsmpc, pi, smith_pi, ratio]
draws: 200
draw_seed: 2026
seeds: [1]
seed_per_draw: true
ranges:
  fuel.gain_scale: {low: 0.7, high: 1.5}
  air.gain_scale: {low: 0.7, high: 1.3}
  fuel.a1_scale: {low: 0.7, high: 1.3}
  fuel.delay_s: {low: 2.0, high: 4.0}
  air.delay_s: {low: 1.0, high: 2.0}
  # sensor noise up to 2 x the default (0.003 L/min, 0.8 g/s): one factor on both flowmeters
  noise_scale: {low: 1.0, high: 2.0, scales: [sensors.fuel_sigma_lpm, sensors.air_sigma_kg_s]}
min_pass_rate: {nsmpc: 0.97}

# Another noise realisation: the robustness campaign's 200 plants (draw seed 2026) with noise seed 2, so a
# figure of robustness.yaml (noise seed 1) can be told apart from its noise draw. Every draw shares the one
# noise sequence, so the seed is a common factor: runs failing on a rich tick, seed 1 -> seed 2, measured
# 2026-12-22: nsmpc 0 -> 2, smith_pi 1 -> 10, pi 8 -> 27, ratio 8 -> 27 (docs/control.md "The noise seed is
# common to every draw"; hil/campaigns/robustness-noise-per-draw.yaml gives each draw its own).
#   shsts-rt hil campaign hil/campaigns/robustness-noise2.yaml --out out/campaign-noise2 --workers 2
name: robustness-noise2
title: "issue 11 ranges, default configuration, noise seed 2"
scenarios: [robustness/nominal]
controllers: [nsmpc, pi, smith_pi, ratio]
draws: 200
draw_seed: 2026
seeds: [2]
ranges:
  fuel.gain_scale: {low: 0.7, high: 1.5}
  air.gain_scale: {low: 0.7, high: 1.3}
  fuel.a1_scale: {low: 0.7, high: 1.3}
  fuel.delay_s: {low: 2.0, high: 4.0}
  air.delay_s: {low: 1.0, high: 2.0}
  # sensor noise up to 2 x the default (0.003 L/min, 0.8 g/s): one factor on both flowmeters
  noise_scale: {low: 1.0, high: 2.0, scales: [sensors.fuel_sigma_lpm, sensors.air_sigma_kg_s]}
min_pass_rate: {nsmpc: 0.97}

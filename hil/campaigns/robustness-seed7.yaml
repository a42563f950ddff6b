# Out of sample: the robustness campaign's ranges and programme with another draw stream (draw seed 7),
# so a change derived on robustness.yaml's draws (seed 2026) is checked on 200 plants it was not derived on.
# NSMPC and the strongest baseline there (smith_pi); the noise-transfer check runs the PI baseline inside
# each run anyway.
#   shsts-rt hil campaign hil/campaigns/robustness-seed7.yaml --out out/campaign-seed7 --workers 2
name: robustness-seed7
title: "issue 11 ranges, default configuration, draw seed 7 (out of sample)"
scenarios: [robustness/nominal]
controllers: [nsmpc, smith_pi]
draws: 200
draw_seed: 7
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

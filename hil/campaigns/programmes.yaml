# Out-of-sample load programmes (hil/scenarios/programmes/): three programmes the controllers were not
# developed on (steps down as well as up, a ramp faster than the fuel dead time, a low load, changes of one
# flow alone, single-channel and lean upsets), on 100 plants drawn over the issue 11 ranges with a draw
# seed no other spec uses, and a noise seed per draw. The robustness campaigns run one programme
# (robustness/nominal); this one asks whether what passes there passes on programmes and plants it was
# not tuned against.
#   shsts-rt hil campaign hil/campaigns/programmes.yaml --out out/campaign-programmes --workers 2
name: programmes
title: "out-of-sample programmes, issue 11 ranges, a noise seed per draw"
scenarios: [programmes/step_down_up, programmes/ramp_step_down, programmes/low_load]
controllers: [nsmpc, lmpc, smith_pi, pi, ratio]
draws: 100
draw_seed: 2027
seeds: [1]
seed_per_draw: true
ranges:
  fuel.gain_scale: {low: 0.7, high: 1.5}
  air.gain_scale: {low: 0.7, high: 1.3}
  fuel.a1_scale: {low: 0.7, high: 1.3}
  fuel.delay_s: {low: 2.0, high: 4.0}
  air.delay_s: {low: 1.0, high: 2.0}
  noise_scale: {low: 1.0, high: 2.0, scales: [sensors.fuel_sigma_lpm, sensors.air_sigma_kg_s]}

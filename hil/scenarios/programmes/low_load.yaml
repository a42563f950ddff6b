# Out-of-sample load programme C (issue 14, session 2026-12-24, second): low load, changes of one flow
# only and lean upsets, with the checks of hil/scenarios/robustness/ (see nominal.yaml there).
#   t = 0     start from rest to 30 % load (fuel 1.569231 L/min, air 0.3 kg/s): the noise and every guard
#             margin are largest relative to the flows here
#   t = 60    30 -> 65 % load step up (fuel +1.831 L/min, air +0.35 kg/s): the step that is measured
#   t = 140   the air alone up 0.65 -> 0.7 kg/s (the mixture leaner: AFR 15.8)
#   t = 200   the fuel alone down 3.4 -> 3.1 L/min (leaner again: AFR 17.3)
#   t = 240   air upset +0.1 V (more air: lean)
#   t = 270   fuel upset -0.1 V (less fuel: lean)
figure: "out-of-sample"
title: "start to 30 %, 30 -> 65 %, air alone up, fuel alone down, lean air then fuel upsets"
duration_s: 320
seed: 1
initial: {fuel_lpm: 0.0, air_kg_s: 0.0}
setpoints:
  - {t_s: 0, fuel_lpm: 1.569231, air_kg_s: 0.3, afr: 14.7}
  - {t_s: 60, fuel_lpm: 3.4, air_kg_s: 0.65}
  - {t_s: 140, fuel_lpm: 3.4, air_kg_s: 0.7}
  - {t_s: 200, fuel_lpm: 3.1, air_kg_s: 0.7}
disturbances:
  - {channel: air, t_s: 240, offset_v: 0.1}
  - {channel: fuel, t_s: 270, offset_v: -0.1}
plant: {}
runs:
  - {name: main}
  - {name: pi_ref, label: "PI baseline (noise-transfer reference)", controller: pi}
metrics: {coordination: true, step_signal: noise_free_reading, step_t_s: 60}
plot: {layout: coordination, fuel_times_afr: false}
checks:
  - {metric: robustness.rich_ticks, max: 0}
  - {metric: robustness.hold_entries, max: 0}
  - {metric: robustness.safe_entries, max: 0}
  - {metric: fuel.overshoot_pct, max: 5.0}
  - {metric: air.overshoot_pct, max: 5.0}
  - {metric: fuel.settling_time_s, max: 40.0}
  - {metric: air.settling_time_s, max: 40.0}
  - {metric: fuel.oscillation_pct, max: 1.0}
  - {metric: air.oscillation_pct, max: 1.0}
  - {metric: fuel.actual_sigma, max_factor_of: {run: pi_ref, factor: 2.0}}

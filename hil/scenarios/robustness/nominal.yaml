# Robustness load programme (issue 11 item 2/4) on the nominal plant, with the default sensor noise.
# Every file in this folder runs the same programme on one plant variation (or a combination), so the
# rows of `hil bench` differ by the plant only:
#   t = 0     start from rest (plant settled at zero flow) to 65 % load: fuel 3.4 L/min, air 0.65 kg/s
#   t = 60    65 -> 100 % load step: fuel 5.230769 L/min (0.068 kg/s), air 1.0 kg/s (within the
#             operator's per-change limits of 2 L/min and 0.5 kg/s)
#   t = 120   ramp down to 80 % in 5 changes 4 s apart (fuel -0.2092 L/min, air -0.04 kg/s each)
#   t = 170   ramp back up to 100 % in 5 changes 4 s apart
#   t = 220   simultaneous upsets in the rich direction: fuel +0.1 V (more fuel), air -0.1 V (less air)
# Checks (issue 11 item 2, the same in every file; fault-free runs): the actual AFR never below afr_min
# (robustness.rich_ticks: every tick except the causal window [t_d, t_d + dead time + T] of the upset,
# where the flows are those of commands computed before any reading showed it: this upset makes the
# mixture rich there whatever the controller; robustness.rich_ticks_total counts every tick), no hold /
# safe entry, overshoot <= 5 % and 2 % settling <= 40 s on the 65 -> 100 % step (the noise-free
# reading: the actual flow delayed by the dead time), no limit cycle (half peak-to-peak of the detrended
# actual flow <= 1 % of the setpoint over the last 20 s of every hold-constant window, i.e. within the
# 2 % settling band), and the actual fuel-flow sigma <= 2 x the PI baseline's (reference run pi_ref).
figure: "robustness"
title: "nominal plant, default sensor noise: start, 65 -> 100 % step, ramps, rich upsets"
duration_s: 300
seed: 1
initial: {fuel_lpm: 0.0, air_kg_s: 0.0}
setpoints:
  - {t_s: 0, fuel_lpm: 3.4, air_kg_s: 0.65, afr: 14.7}
  - {t_s: 60, fuel_lpm: 5.230769, air_kg_s: 1.0}
  - {t_s: 120, fuel_lpm: 5.021538, air_kg_s: 0.96}
  - {t_s: 124, fuel_lpm: 4.812308, air_kg_s: 0.92}
  - {t_s: 128, fuel_lpm: 4.603077, air_kg_s: 0.88}
  - {t_s: 132, fuel_lpm: 4.393846, air_kg_s: 0.84}
  - {t_s: 136, fuel_lpm: 4.184615, air_kg_s: 0.80}
  - {t_s: 170, fuel_lpm: 4.393846, air_kg_s: 0.84}
  - {t_s: 174, fuel_lpm: 4.603077, air_kg_s: 0.88}
  - {t_s: 178, fuel_lpm: 4.812308, air_kg_s: 0.92}
  - {t_s: 182, fuel_lpm: 5.021538, air_kg_s: 0.96}
  - {t_s: 186, fuel_lpm: 5.230769, air_kg_s: 1.0}
disturbances:
  - {channel: fuel, t_s: 220, offset_v: 0.1}
  - {channel: air, t_s: 220, offset_v: -0.1}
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

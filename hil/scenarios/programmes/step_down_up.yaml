# Out-of-sample load programme A (issue 14 review): a programme the controller was not developed on,
# with the checks of hil/scenarios/robustness/ (see nominal.yaml there for what each one means).
#   t = 0     start from rest straight to 80 % load (fuel 4.184615 L/min, air 0.8 kg/s)
#   t = 60    80 -> 50 % load step down (fuel -1.569 L/min, air -0.3 kg/s)
#   t = 130   50 -> 85 % load step up (fuel +1.831 L/min, air +0.35 kg/s): the step that is measured
#   t = 200   air upset -0.1 V alone (less air: the mixture goes rich until the fuel follows the air down)
#   t = 250   fuel upset +0.1 V alone (more fuel: rich until the fuel loop takes it out)
# The upsets come one at a time, 50 s apart, so each has its own causal window (rich_ticks) and the
# coordinator sees a single-channel upset, not the pair of nominal.yaml.
figure: "out-of-sample"
title: "start to 80 %, 80 -> 50 -> 85 % steps, air then fuel rich upsets"
duration_s: 300
seed: 1
initial: {fuel_lpm: 0.0, air_kg_s: 0.0}
setpoints:
  - {t_s: 0, fuel_lpm: 4.184615, air_kg_s: 0.8, afr: 14.7}
  - {t_s: 60, fuel_lpm: 2.615384, air_kg_s: 0.5}
  - {t_s: 130, fuel_lpm: 4.446154, air_kg_s: 0.85}
disturbances:
  - {channel: air, t_s: 200, offset_v: -0.1}
  - {channel: fuel, t_s: 250, offset_v: 0.1}
plant: {}
runs:
  - {name: main}
  - {name: pi_ref, label: "PI baseline (noise-transfer reference)", controller: pi}
metrics: {coordination: true, step_signal: noise_free_reading, step_t_s: 130}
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

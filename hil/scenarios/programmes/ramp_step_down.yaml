# Out-of-sample load programme B (issue 14 review): a programme the controller was not developed on,
# with the checks of hil/scenarios/robustness/ (see nominal.yaml there for what each one means).
#   t = 0     start from rest to 50 % load (fuel 2.615385 L/min, air 0.5 kg/s)
#   t = 60    ramp 50 -> 100 % in 10 changes 3 s apart (fuel +0.2615 L/min, air +0.05 kg/s each):
#             faster than the fuel dead time, so the ramp is still climbing when the first change shows
#   t = 150   100 -> 70 % load step down (fuel -1.569 L/min, air -0.3 kg/s): the step that is measured
#   t = 220   simultaneous rich upsets: fuel +0.1 V, air -0.1 V (as nominal.yaml's at 220 s)
#   t = 260   fuel upset -0.1 V on top (the fuel's offset back to zero: a lean step of the fuel input)
figure: "out-of-sample"
title: "start to 50 %, fast ramp to 100 %, 100 -> 70 % step, rich pair then lean fuel upset"
duration_s: 300
seed: 1
initial: {fuel_lpm: 0.0, air_kg_s: 0.0}
setpoints:
  - {t_s: 0, fuel_lpm: 2.615384, air_kg_s: 0.5, afr: 14.7}
  - {t_s: 60, fuel_lpm: 2.876923, air_kg_s: 0.55}
  - {t_s: 63, fuel_lpm: 3.138461, air_kg_s: 0.6}
  - {t_s: 66, fuel_lpm: 3.4, air_kg_s: 0.65}
  - {t_s: 69, fuel_lpm: 3.661538, air_kg_s: 0.7}
  - {t_s: 72, fuel_lpm: 3.923077, air_kg_s: 0.75}
  - {t_s: 75, fuel_lpm: 4.184615, air_kg_s: 0.8}
  - {t_s: 78, fuel_lpm: 4.446154, air_kg_s: 0.85}
  - {t_s: 81, fuel_lpm: 4.707692, air_kg_s: 0.9}
  - {t_s: 84, fuel_lpm: 4.969231, air_kg_s: 0.95}
  - {t_s: 87, fuel_lpm: 5.230769, air_kg_s: 1.0}
  - {t_s: 150, fuel_lpm: 3.661538, air_kg_s: 0.7}
disturbances:
  - {channel: fuel, t_s: 220, offset_v: 0.1, until_s: 260}
  - {channel: air, t_s: 220, offset_v: -0.1}
plant: {}
runs:
  - {name: main}
  - {name: pi_ref, label: "PI baseline (noise-transfer reference)", controller: pi}
metrics: {coordination: true, step_signal: noise_free_reading, step_t_s: 150}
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

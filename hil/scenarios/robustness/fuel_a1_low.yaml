# Robustness load programme on a varied plant: fuel lag a1 0.7 x.
# The programme and the checks are those of nominal.yaml (see there); only `plant:` differs.
figure: "robustness"
title: "fuel lag a1 0.7 x: start, 65 -> 100 % step, ramps, rich upsets"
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
plant: {"fuel.a1_scale": 0.7}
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

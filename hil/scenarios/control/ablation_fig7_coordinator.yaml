# Ablation of the coordinator on paper Fig. 7 (hil/scenarios/fig7_*.yaml's timing, which was also
# control/report.py's: +0.1 V on the air at 50 s, 150 s, noise-free), formerly report.py's coordinator and
# afr_min ablation tables. One run per variant; the first run is Fig. 7's coordinated run.
figure: "ablation (Fig. 7 coordinator)"
title: "+0.1 V on the air at 50 s: coordinator and afr_min variants"
duration_s: 150
seed: 7
plant: {sensors.noise: false, sensors.fuel_quantum_lpm: 0.0, sensors.air_quantum_kg_s: 0.0}
control: {envelope.fuel_gain_factors: [0.95, 1.05], envelope.air_gain_factors: [0.95, 1.05],
          envelope.fuel_delay_margin_s: 0.0, envelope.air_delay_margin_s: 0.0}
initial: {fuel_lpm: 5.230769, air_kg_s: 1.0}
setpoints:
  - {t_s: 0, fuel_lpm: 5.230769, air_kg_s: 1.0, afr: 14.7}
disturbances:
  - {channel: air, t_s: 50, offset_v: 0.1}
runs:
  - {name: default, label: "default"}
  - {name: uncoordinated, label: "off (coordinator.enabled false)", control: {coordinator.enabled: false}}
  - {name: fixed_gains, label: "fixed gains (fuzzy off)", control: {coordinator.fuzzy: false}}
  - {name: follow_total, label: "follow the other's total deviation", control: {coordinator.follow: total}}
  - {name: self_terms, label: "symmetric self-terms (self_weight 1)", control: {coordinator.self_weight: 1.0}}
  - {name: base_integral, label: "base integral ki0 0.05 / 0.01",
     control: {coordinator.ki0_fuel: 0.05, coordinator.ki0_air: 0.01}}
  - {name: lead, label: "lead 1 s on the air deviation", control: {coordinator.lead_s: 1.0}}
  - {name: afr_min_target, label: "envelope.afr_min 14.7 (= the target)", control: {envelope.afr_min: 14.7}}
metrics: {coordination: true}
plot: {layout: coordination}
checks:
  - {metric: coordination.ratio_error_iae, run: default, max_factor_of: {run: uncoordinated, factor: 1.0}, strict: true}
  - {metric: coordination.rich_time_s, run: default, max: 0.0}

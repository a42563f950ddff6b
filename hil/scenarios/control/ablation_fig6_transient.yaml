# Paper Fig. 6's ratio-consistent step 65 -> 100 % (hil/scenarios/fig6_matched_responses.yaml's timing,
# which was also control/report.py's): the setpoint-transient select at the target ratio and afr_min,
# formerly report.py's "Fig 6 variant" and afr_min tables (lean and rich peak of the actual AFR error,
# rich time, overshoot), and the command order of a rising transient (envelope.air_leads, issue 14).
figure: "ablation (Fig. 6 transient)"
title: "both setpoints 65 -> 100 % at 10 s: transient select and afr_min variants"
duration_s: 100
seed: 6
plant: {sensors.noise: false, sensors.fuel_quantum_lpm: 0.0, sensors.air_quantum_kg_s: 0.0}
control: {envelope.fuel_gain_factors: [0.95, 1.05], envelope.air_gain_factors: [0.95, 1.05],
          envelope.fuel_delay_margin_s: 0.0, envelope.air_delay_margin_s: 0.0}
initial: {fuel_lpm: 3.4, air_kg_s: 0.65}
setpoints:
  - {t_s: 0, fuel_lpm: 3.4, air_kg_s: 0.65, afr: 14.7}
  - {t_s: 10, fuel_lpm: 5.230769, air_kg_s: 1.0}
runs:
  - {name: default, label: "default"}
  - {name: no_transient, label: "no transient select at the target (afr_min 14.0 throughout)",
     control: {envelope.transient_at_target: false}}
  - {name: afr_min_target, label: "envelope.afr_min 14.7 (= the target)", control: {envelope.afr_min: 14.7}}
  - {name: reading_led, label: "the fuel always first, after the air reading (envelope.air_leads false)",
     control: {envelope.air_leads: false}}
metrics: {coordination: true}
plot: {layout: coordination}
checks:
  - {metric: coordination.rich_time_s, run: default, max: 0.0}

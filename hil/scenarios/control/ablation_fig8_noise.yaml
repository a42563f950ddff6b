# Paper Fig. 8's upset (+0.1 V on the fuel at 50 s, 150 s) with the plant's sensor noise and quantisation
# on (the paper's Fig. 8 and the acceptance cases are noise-free): does the coordinator still gain, and
# what does a dead band on the followed deviation buy. Formerly control/report.py's "with the plant's
# sensor noise on" table (seed 0 there; the bench runs noisy scenarios over its seeds 1..N too).
figure: "ablation (Fig. 8 with sensor noise)"
title: "+0.1 V on the fuel at 50 s, sensor noise on: coordinator variants"
duration_s: 150
seed: 8
plant: {sensors.noise: true}
control: {envelope.fuel_gain_factors: [0.95, 1.05], envelope.air_gain_factors: [0.95, 1.05],
          envelope.fuel_delay_margin_s: 0.0, envelope.air_delay_margin_s: 0.0}
initial: {fuel_lpm: 5.230769, air_kg_s: 1.0}
setpoints:
  - {t_s: 0, fuel_lpm: 5.230769, air_kg_s: 1.0, afr: 14.7}
disturbances:
  - {channel: fuel, t_s: 50, offset_v: 0.1}
runs:
  - {name: default, label: "default"}
  - {name: uncoordinated, label: "off (coordinator.enabled false)", control: {coordinator.enabled: false}}
  - {name: deadband, label: "dead band 0.003 on the followed air deviation", control: {coordinator.deadband: 0.003}}

metrics: {coordination: true}
plot: {layout: coordination}
checks:
  - {metric: coordination.rich_time_s, run: default, max: 0.0}

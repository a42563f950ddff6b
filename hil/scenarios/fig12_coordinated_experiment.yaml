# Paper Fig. 12 (experiment): coordinated control at 0.068 kg/s fuel and 1.0 kg/s air; an upward air
# disturbance ("the air flow rate will fluctuate upward and recover": +0.1 V on the servo amplifier for
# 5 s from t = 50 s) and the fuel follows. Sensor noise on. Drawn as the paper does: fuel in g/s on its
# own axis (x 14.7 would magnify its +-0.5 g/s noise). Acceptance: the fuel follows the air in the same
# direction (follow gain > 0, as fig8 for the other direction), the peak AFR error is not worse than
# without coordination, and the mixture is never rich.
figure: "Fig. 12"
title: "experiment: coordinated control, upward air disturbance at 50 s, with sensor noise"
duration_s: 150
seed: 12
# The paper's figures are simulations of a controller that knows its plant: they run as after
# `shsts-rt identify --apply` on this rig, i.e. with the envelope's model uncertainty narrowed to what
# identification leaves (gain +-5 %, dead time exact). The default, unidentified configuration (gain
# 0.7-1.5 x, dead time +-1 s) is held to the robustness scenarios (hil/scenarios/robustness/).
control: {envelope.fuel_gain_factors: [0.95, 1.05], envelope.air_gain_factors: [0.95, 1.05],
          envelope.fuel_delay_margin_s: 0.0, envelope.air_delay_margin_s: 0.0}
initial: {fuel_lpm: 5.230769, air_kg_s: 1.0}
setpoints:
  - {t_s: 0, fuel_lpm: 5.230769, air_kg_s: 1.0, afr: 14.7}
disturbances:
  - {channel: air, t_s: 50, offset_v: 0.1, until_s: 55}
plant: {sensors.noise: true}
runs:
  - {name: coordinated, label: "with coordinator"}
  - {name: uncoordinated, label: "without coordinator", control: {coordinator.enabled: false}}
metrics: {coordination: true}
plot: {layout: coordination, fuel_times_afr: false}
checks:
  - {metric: coordination.follow_gain_fuel, run: coordinated, min: 0.0, strict: true}
  - {metric: coordination.ratio_error_peak_pct, run: coordinated,
     max_factor_of: {run: uncoordinated, factor: 1.0}}
  - {metric: coordination.rich_time_s, run: coordinated, max: 0.0}

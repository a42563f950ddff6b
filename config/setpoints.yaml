# Operator setpoints: the seed for a fresh state directory. The running daemon keeps
# <state dir>/setpoints.yaml current (`shsts-rt set ...`); edit that file + SIGHUP works too.
# The paper's coordinated operating point (Fig. 6): fuel 0.068 kg/s = 5.2308 L/min at 780 kg/m3, air 1.0 kg/s.
fuel_lpm: 5.2308
air_kg_s: 1.0
afr: 14.7
fuel_mode: auto
air_mode: auto

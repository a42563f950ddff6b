# expect: fuel_lpm
fuel_lpm: -1.0
air_kg_s: 1.0

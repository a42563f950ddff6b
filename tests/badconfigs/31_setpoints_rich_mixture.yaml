# expect: rich mixture
fuel_lpm: 5.23
air_kg_s: 0.5
afr: 14.7

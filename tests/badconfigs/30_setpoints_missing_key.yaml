# expect: air_kg_s
fuel_lpm: 5.23

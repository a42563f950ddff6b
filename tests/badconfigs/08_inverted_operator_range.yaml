# expect: operator.air_range_kg_s
operator:
  air_range_kg_s: [2.0, 0.0]

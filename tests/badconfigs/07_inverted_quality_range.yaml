# expect: quality.fuel_range_lpm
quality:
  fuel_range_lpm: [25.0, -0.5]

# expect: fallback.safe_fuel_cmd_v
fallback:
  safe_fuel_cmd_v: 12.0

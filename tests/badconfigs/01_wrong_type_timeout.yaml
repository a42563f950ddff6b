# expect: plc.timeout_s
plc:
  timeout_s: fast

# expect: plc.timeout_s
loop:
  period_s: 1.0
plc:
  timeout_s: 2.0

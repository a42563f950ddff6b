# expect: plc.timeout_s
loop:
  period_s: 0.1
plc:
  timeout_s: 0.15

# expect: control.period_s
control:
  period_s: 2.0

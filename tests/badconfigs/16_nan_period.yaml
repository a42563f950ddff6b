# expect: loop.period_s
loop:
  period_s: .nan

# expect: loop.perod_s
loop:
  perod_s: 1.0

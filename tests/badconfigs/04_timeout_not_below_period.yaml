# expect: plc.timeout_s
# 3 x 0.3 s of PLC I/O cannot fit in 0.8 x 1.0 s
plc:
  timeout_s: 0.3

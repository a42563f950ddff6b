# expect: plc.port
plc:
  port: 70000

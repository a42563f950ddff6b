# expect: plc.port
plc:
  port: true

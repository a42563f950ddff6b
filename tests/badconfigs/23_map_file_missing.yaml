# expect: plc.map
plc:
  map: does-not-exist/plc.yaml

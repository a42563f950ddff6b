# expect: holding_registers.heartbeat
input_registers:
  fuel_flow:      {address: 0, type: float32}
  air_flow:       {address: 2, type: float32}
  plc_status:     {address: 4, type: uint16}
  heartbeat_echo: {address: 5, type: uint16}
  plc_cycle:      {address: 6, type: uint16}
holding_registers:
  fuel_cmd:       {address: 0, type: float32, min: 0.0, max: 10.0}
  air_cmd:        {address: 2, type: float32, min: -10.0, max: 10.0}
  command_word:   {address: 5, type: uint16}

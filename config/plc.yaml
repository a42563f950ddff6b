# Field-PLC register map (interfaces.md §1). The daemon (Modbus client) and the emulator (Modbus server)
# are both built from this one file: a different PLC program may move addresses, change the word order or
# use scaled integers by editing this file alone.
#
# Addresses are 0-based PDU addresses (what goes on the wire; "30001"/"40001" are address 0).
# type: float32 (two registers), uint16, int16 (one register).
# scale (integer types only): engineering value = raw / scale.
# min/max (holding registers): the PLC rejects writes outside [min, max] with Modbus exception 3.
unit_id: 1
word_order: big          # big = ABCD (high word first), little = CDAB
input_registers:         # FC4, written by the PLC
  fuel_flow:      {address: 0, type: float32, unit: L/min}
  air_flow:       {address: 2, type: float32, unit: kg/s}
  plc_status:     {address: 4, type: uint16}
  heartbeat_echo: {address: 5, type: uint16}
  plc_cycle:      {address: 6, type: uint16}
holding_registers:       # FC3 read / FC16 write, written by the daemon
  fuel_cmd:       {address: 0, type: float32, unit: V, min: 0.0, max: 10.0}
  air_cmd:        {address: 2, type: float32, unit: V, min: -10.0, max: 10.0}
  heartbeat:      {address: 4, type: uint16}
  command_word:   {address: 5, type: uint16}

# expect: YAML syntax error
plc:
	host: 127.0.0.1

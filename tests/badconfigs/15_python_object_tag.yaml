# expect: YAML syntax error
# yaml.safe_load refuses arbitrary Python objects: nothing here is ever executed
plc: !!python/object/apply:os.system ["echo pwned > /tmp/shsts-rt-pwned"]

# expect: control.default
control:
  default: magic

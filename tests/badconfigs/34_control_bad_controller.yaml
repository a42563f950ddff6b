# expect: control.controller
control:
  controller: magic

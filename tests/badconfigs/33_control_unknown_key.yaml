# expect: control.fuel.rbf.etta
control:
  fuel:
    rbf:
      etta: 0.1

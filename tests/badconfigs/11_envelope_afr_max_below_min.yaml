# expect: control.envelope.afr_max
control:
  envelope:
    afr_min: 14.0
    afr_max: 12.0

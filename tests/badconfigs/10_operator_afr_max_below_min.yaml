# expect: operator.afr_max
operator:
  afr_max: 10.0

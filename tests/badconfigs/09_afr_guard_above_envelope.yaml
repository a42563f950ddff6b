# expect: limits.afr_guard
# the daemon's rich guard must not be looser than the controller's envelope minimum
limits:
  afr_guard: 16.0

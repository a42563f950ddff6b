# shsts-rt daemon configuration (interfaces.md §5). Validate with: shsts-rt check-config config/shsts-rt.yaml
# Every key is optional; the values below are the defaults, written out so the file documents them.
plc:
  host: 127.0.0.1
  port: 5020
  timeout_s: 0.15          # bounds every Modbus request and connect attempt (3 x 0.15 s < 0.8 x period)
  map: ""                  # register map; "" = the packaged plc.yaml (relative paths: relative to this file)
  wait_at_start: true      # false: exit 3 if the PLC is unreachable after start_attempts periods
  start_attempts: 5
loop:
  period_s: 1.0            # control period T, also the dt of the algorithms (given here only)
  tick_budget: 0.8         # all PLC I/O of one tick is cut at this x T
  overrun_fraction: 0.5    # a tick starting later than this x T after its deadline counts as an overrun
quality:
  fuel_range_lpm: [-0.5, 25.0]   # flowmeter span with margin; outside: BAD
  air_range_kg_s: [-0.05, 3.0]
  fuel_max_rate_lpm_s: 15.0      # faster than the pump can move the flow: a spike, BAD
  air_max_rate_kg_s_s: 1.5
  stale_ticks: 2                 # plc_cycle unchanged this many ticks: every input BAD (stale)
  stuck_ticks: 5                 # bit-identical reading this many ticks while its command moved
  stuck_min_cmd_change_v: 0.2    #   by at least this much in total: BAD (frozen transmitter)
  fuel_dead_ticks: 4             # ticks before a command change can show in the reading (3 s delay + lag)
  air_dead_ticks: 2              #   (air: 1 s delay + 0.5 s servo lag)
  echo_lag_ticks: 2              # heartbeat_echo further behind: alarm (PLC not accepting writes)
  air_stuck_travel_kg_s: 0.01    # air: bit-identical readings while k' * sum|u + bias| * T (beyond the dead
                                 #   time) implies this much valve travel: BAD (frozen transmitter)
  # residual monitor: each reading against the channel's one model (control.fuel.model, control.air.model)
  # driven by the applied commands. A residual that grows while the commands move is model error (soft:
  # advisory alarms model_residual_<ch> / model_mismatch_<ch>, never a fuel cut); one that moves while
  # the commands are still is the sensor's (hard: hold -> safe).
  residual_check: true
  fuel_residual_max_lpm: 0.3     # |residual| above this for residual_persist_ticks (3x at once): BAD
  air_residual_max_kg_s: 0.1
  residual_persist_ticks: 3
  residual_bias_tau_s: 120.0     # fuel: slow input-bias adaptation (a +-0.1 V disturbance is not a fault)
  air_observer_tau_s: 5.0        # air: PI observer (input bias + level) double pole
  fuel_noise_max_lpm: 0.2        # RMS of the residual's steps over noise_window_ticks above this: BAD
  air_noise_max_kg_s: 0.03
  noise_window_ticks: 6
fallback:
  hold_ticks: 3            # bad input / link loss: hold the outputs this many ticks, then the safe state
  recover_ticks: 2         # good ticks in a row before resuming (bumpless, controller re-initialised)
  safe_fuel_cmd_v: 0.0     # = the PLC's own forced fallback (interfaces.md §1)
  safe_air_cmd_v: 0.0      # 0 V: the air valve holds its position
  # After the safe state fuel stays at 0 V (lockout) until `shsts-rt set resume` (a fuel cut is a flame-out;
  # re-admitting fuel is a re-light decision). true: leave the safe state by itself once the inputs are
  # good again, at most max_auto_recoveries per window_s, then lockout. Hold recovers by itself either way.
  auto_recover: false
  max_auto_recoveries: 3
  window_s: 3600.0
  auto_reset_plc_watchdog: false   # a PLC watchdog trip is reset only by `shsts-rt set reset plc`
                                   #   (that clears the PLC's latch; fuel still needs `set resume`)
  resume_ramp_lpm_per_s: 0.2   # re-admission: the fuel reference rises from the measured flow at this rate,
                               #   never above what the measured air burns at control.envelope.afr_min
  readback_check: true     # read back the holding registers each tick: another writer -> foreign_writer,
                           #   safe state, lockout (one FC3 per tick more)
  foreign_quiet_ticks: 5   # resume refused until no foreign write was seen for this many ticks
limits:
  fuel_slew_v_per_tick: 5.0
  air_slew_v_per_tick: 10.0
  afr_guard: 13.5          # measured AFR below this: fuel may not rise, air may not fall
  guard_min_fuel_kg_s: 0.002
operator:
  socket: ""               # "" = $RUNTIME_DIRECTORY/shsts-rt.sock under systemd, else <state dir>/shsts-rt.sock
  socket_mode: 0660        # octal (YAML 1.1): owner + group (the operators' group); never others
  fuel_range_lpm: [0.0, 15.0]
  air_range_kg_s: [0.0, 2.0]
  afr_max: 80.0            # leanest accepted setpoint pair / AFR target (rich side: control.envelope.afr_min)
  max_fuel_step_lpm: 2.0   # per change (a step of exactly the limit is accepted: rounding is tolerated)
  max_air_step_kg_s: 0.5
  max_fuel_rate_lpm_per_min: 4.0   # and as a rate: the changes accepted over the last 60 s (loop time) add up
  max_air_rate_kg_s_per_min: 1.0   #   to at most this (five quick `set`s cannot walk fuel 5 L/min up)
  max_manual_step_v: 2.0   # manual voltage against the present command
  max_connections: 16      # operator connections at once; one more gets a one-line refusal and is closed
  request_timeout_s: 5.0   # per request: reading it and writing the reply (a client that never reads is dropped)
  setpoints_seed: ""       # first-start setpoints (no <state dir>/setpoints.yaml yet); "" = the packaged one
historian:
  enabled: true
  file: historian.sqlite   # in the state directory
  synchronous: NORMAL      # NORMAL survives a crash / SIGKILL; FULL also a power cut (fsync per tick)
  retention_days: 30       # rows older than this are pruned (about 34 MB a day at 1 Hz); 0 = keep all
  prune_interval_s: 3600   # pruning runs this often, in a thread on its own connection (never in the tick)
  max_size_mb: 0           # a cap on the database size (reached: like a full disk); 0 = no cap
  # a full disk (or the cap): one `historian` alarm, control goes on, rows queued (up to an hour) and the
  # write retried with a back-off; on recovery the queue is written and the WAL checkpointed (TRUNCATE)
log:
  format: auto             # auto: JSON lines under systemd, readable console otherwise
  level: info
emulator:
  plant: ""                # `run --emulator` only: plant model; "" = the packaged plant.yaml
state_dir: ""              # "" = $STATE_DIRECTORY (systemd StateDirectory=), else ./state
control: {}                # the controllers (shsts_rt/control/config.py, docs/control.md); {} = defaults

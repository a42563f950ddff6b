# SHSTS plant model (Cai, Guo, Liu 2020, eqs 1-12, Tables 2 and 3): the emulator's physics.
# Physical parameters only: the transfer-function coefficients are computed from them
# (shsts_rt/sim/plant/fuel.py, air.py). SI units unless the key says otherwise.
# NB (PyYAML): write floats with a dot and a signed exponent (2.0e-5, 1.0e+6); "20e-6" is read as a string.
#
# Validate with:  .venv/bin/python -c "from shsts_rt.sim.plant import load_plant_config as l; print(l('config/plant.yaml'))"

fuel:                       # eq 1: G_f1 = b0 / (a2 s^2 + a1 s + a0); eq 2: 3 s gear-flowmeter delay
  # ---- Table 2 ----
  R_re_ohm: 7.56            # rotor equivalent resistance (Table 2 "R'_2")
  J_T_kg_m2: 0.054
  B_T_nms_per_rad: 0.045
  C_p_m3_per_pa_s: 9.25e-11
  mu_pa_s: 2.34e-3
  D_p_m3_per_rev: 2.0e-5    # 20 mL/rev
  rho_kg_m3: 780.0          # aviation kerosene; fuel_density_kg_per_l = 0.78
  A0_m2: 8.478e-6           # nozzle cross-section (Table 2 "A")
  l_m: 12.0
  d_m: 0.01
  C_d: 0.6
  eta_m: 0.87
  m_p: 3
  delay_s: 3.0              # tau (Table 2); robustness tests vary it
  # ---- not given by the paper: chosen ----
  # p2* (operating spout pressure): 1.34 MPa. With it Table 2 gives a1 = 6.80e-3 in SI units, i.e. the
  # paper's nominal a1 = 680 after its (unstated) x1e5 normalisation (Fig. 4: 680 +- 20 % = 816 / 544);
  # then a2 = 6.234, a0 = 1826.8 normalised, poles -106.3 and -2.756 rad/s.
  p2_pa: 1.34e+6
  # K_f: a standard inverter maps 0-10 V to 0-50 Hz, so 5 Hz/V.
  K_f_hz_per_v: 5.0
  # K_int: chosen so that the unloaded, leak-free pump (C_p = 0, R = 0 in eq 1) turns at synchronous speed:
  # 5 Hz/V with 3 pole pairs = 100 rpm/V, x 20 mL/rev = 2.0 L/min per volt (the notes' physical bound).
  # b0 = (K2 + pi/30 B_T) * 2.0 L/min/V -> K_int = 60 b0 / (K1 K_f D_p) = 0.2995. With the real load
  # (nozzle + pipe resistance R and leakage C_p) the static gain is then b0/a0 = 1.553 L/min per volt:
  # 13 % leakage loss and 11 % motor slip. 1 L/min needs 0.644 V, 1.5 L/min 0.966 V, 0.068 kg/s
  # (5.23 L/min) 3.37 V; full scale 10 V = 15.5 L/min. (tests/test_plant.py checks this derivation.)
  K_int: 0.2995
  u_min_v: 0.0              # frequency-inverter input range (interfaces.md: 0 ... 10 V)
  u_max_v: 10.0
  # ---- robustness-test variation (scenarios override these with replace_path) ----
  a1_scale: 1.0             # a1 -> a1 * a1_scale (Fig. 4: 1.2 and 0.8)
  gain_scale: 1.0           # b0 -> b0 * gain_scale

air:                        # eqs 3-12
  # ---- Table 3 ----
  K_s1_a_per_v: 0.3
  K_s2_m_per_a: 0.00033
  T_v_s: 0.5
  K_sq_m2_per_s: 0.048      # Table 3 prints the unit kg m^-1 s^-1; K_sq/A_p must be 1/s, so m^2/s
  A_p_m2: 0.002
  M_t_kg: 5.5
  V_t_m3: 0.003
  beta_e_pa: 6.8e+8
  K_ce_m3_per_pa_s: 6.25e-10  # -> omega_h = 812 rad/s, zeta_h = 0.349 (eq 8)
  R_j_per_kg_k: 287.0
  T_k: 300.0
  k: 1.4
  C_d1: 0.6
  w_m: 0.0785
  p_s_pa: 1.0e+6
  delay_s: 1.0              # tau_1, on the air-flow measurement (interfaces.md: air_flow carries it)
  # ---- not given by the paper: chosen ----
  # Valve stroke: 20 mm. 1.0 kg/s needs 9.1 mm (eq 9, choked), 0.8 kg/s 7.3 mm; full stroke passes
  # 1.91 kg/s (subsonic by then), so 0.8-1.0 kg/s sits mid-stroke with margin both ways.
  x_max_m: 0.02
  # nonlinear = eq 9 (choked and subsonic branches) against the combustor back-pressure; linear = eq 10.
  valve_model: nonlinear
  # Eq 10's K_s3 prints k/(k+1) where eq 9's choked branch has sqrt(k/(k+1)): 83.9 vs 109.9 kg/(s m).
  # choked = consistent with eq 9 (default); printed = the formula exactly as printed.
  eq10_gain: choked
  # Combustor back-pressure (not given): the combustor exhausts through a choked nozzle, so p grows with
  # the mass flow: p = max(ambient, 0.4 MPa per kg/s * q_a). At 1.0 kg/s p/p_s = 0.40 (choked, as the
  # paper assumes: "much less than the source pressure"); the valve goes subsonic above 1.32 kg/s.
  combustor_pa_per_kg_s: 4.0e+5
  ambient_pa: 101325.0
  u_min_v: -10.0            # servo-amplifier input range (interfaces.md: -10 ... +10 V)
  u_max_v: 10.0
  gain_scale: 1.0           # robustness variation of the valve mass-flow gain

sensors:
  # Paper Sec. 5.2 quotes the closed-loop accuracy as +-0.01 L/min and +-2.5 g/s. Reading those as ~3 sigma
  # of the flowmeter noise: sigma 0.003 L/min and 0.8 g/s. Quantisation: 0.001 L/min (gear-meter pulse
  # resolution at a 1 s gate) and 0.1 g/s. Seeded numpy Generator (the --seed / Plant(seed=)).
  noise: true
  fuel_sigma_lpm: 0.003
  air_sigma_kg_s: 0.0008
  fuel_quantum_lpm: 0.001
  air_quantum_kg_s: 0.0001

# Scheduled input-voltage offsets, e.g. Fig. 5: [{channel: fuel, t_s: 50.0, offset_v: 0.1}]
disturbances: []

# CyberShip II, the second parameter set that circulates in later tracking-control papers.
# It differs from Skjetne 2004 in the sway/yaw damping coefficients marked "alt"; the rigid-body,
# added-mass and surge values are those of Skjetne 2004.
name: CyberShip II (later-papers set)
source: >-
  Sway and yaw damping as quoted in later CyberShip II tracking-control papers (Y_v, Y_|v|v, Y_r,
  N_v, N_|v|v, N_r, N_|r|v, N_|v|r); everything else from Skjetne, Smogeli, Fossen, IFAC CAMS 2004.
  Transcribed 2026-12-14.
rigid_body:
  m: 23.8          # mass [kg]
  Iz: 1.760        # moment of inertia about z [kg m^2]
  xg: 0.046        # longitudinal centre of gravity [m]
added_mass:
  X_udot: -2.0     # [kg]
  Y_vdot: -10.0    # [kg]
  Y_rdot: 0.0      # [kg m]
  N_vdot: 0.0      # [kg m]
  N_rdot: -1.0     # [kg m^2]
damping:
  X_u: -0.72253    # [kg/s]
  X_uu: -1.32742   # X_|u|u [kg/m]
  X_uuu: -5.86643  # [kg s/m^2]
  Y_v: -0.8612     # [kg/s]        alt
  Y_vv: -36.2823   # Y_|v|v [kg/m] alt
  Y_rv: -0.805     # Y_|r|v [kg]
  Y_r: 0.1079      # [kg m/s]      alt
  Y_vr: -0.845     # Y_|v|r [kg]
  Y_rr: -3.450     # Y_|r|r [kg m]
  N_v: 0.1052      # [kg m/s]      alt
  N_vv: 5.0437     # N_|v|v [kg]   alt
  N_rv: 0.08       # N_|r|v [kg m] alt
  N_r: -0.5        # [kg m^2/s]    alt
  N_vr: 0.13       # N_|v|r [kg m] alt
  N_rr: -0.750     # N_|r|r [kg m^2]

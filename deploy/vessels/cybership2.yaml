# CyberShip II, a 1:70 scale replica of a supply ship (Marine Cybernetics Laboratory, NTNU).
# Length 1.255 m, mass 23.8 kg.
name: CyberShip II (Skjetne 2004)
source: >-
  R. Skjetne, O. Smogeli, T. I. Fossen, "Modeling, identification, and adaptive maneuvering of
  CyberShip II: a complete design with experiments", Proc. IFAC CAMS 2004, pp. 203-208 (reference
  [16] of Yang, Du, Guo, Li). Values as several independent public implementations agree on them;
  transcribed 2026-12-14.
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
  Y_v: -0.88965    # [kg/s]
  Y_vv: -36.47287  # Y_|v|v [kg/m]
  Y_rv: -0.805     # Y_|r|v [kg]
  Y_r: -7.250      # [kg m/s]
  Y_vr: -0.845     # Y_|v|r [kg]
  Y_rr: -3.450     # Y_|r|r [kg m]
  N_v: 0.03130     # [kg m/s]
  N_vv: 3.95645    # N_|v|v [kg]
  N_rv: 0.130      # N_|r|v [kg m]
  N_r: -1.900      # [kg m^2/s]
  N_vr: 0.080      # N_|v|r [kg m]
  N_rr: -0.750     # N_|r|r [kg m^2]

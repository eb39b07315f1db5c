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
# A virtual omniX thruster frame for driving CyberShip II through ArduPilot Rover (issue 12; the
# real CyberShip II has tunnel thrusters and azimuths, not this). Read by service.config.frame;
# the service's force -> RC override map and the ArduPilot physics both use these numbers, and
# deploy/ardupilot/cybership2-omni.parm must agree with them (FRAME_TYPE 2, MOT_THST_EXPO,
# SERVO1-4_MIN/TRIM/MAX, RC1/3/4_MIN/TRIM/MAX/DZ).
# Four thrusters at the corners of a 1.0 m x 0.24 m rectangle, each 45 deg off the centreline,
# in ArduPilot's omniX motor order (throttle/steering/lateral factors +-1):
#   motor 1 front starboard pointing forward-port, motor 2 aft starboard forward-starboard,
#   motor 3 aft port forward-port, motor 4 front port forward-starboard.
# Each axis alone then reaches 4 T cos 45 = 19.8 N surge and sway and 4 T (0.5 + 0.12) sin 45 =
# 12.3 N m yaw with T = 7 N. ArduPilot's mixer keeps every motor within +-1, so the forces
# reachable together satisfy |X|/19.8 + |Y|/19.8 + |N|/12.3 <= 1: on the paper's run (max |X|
# 4.8 N, |Y| 6.9 N, |N| 5.0 N m, not at once) that sum peaks at 0.75 at t = 0 and 0.63 after
# 1 s, a margin of 25-37 %. The price of a larger T: ArduPilot's throttle and lateral inputs
# are whole percent, 0.20 N steps here (yaw 1/4500, 0.003 N m).
frame:
  type: omniX                      # ArduPilot FRAME_TYPE 2
  thrust_expo: 0.0                 # linear thrusters; = MOT_THST_EXPO [1]
  pwm: {min_us: 1000, trim_us: 1500, max_us: 2000, dead_band_us: 0}   # SERVOn_MIN/TRIM/MAX [us]
  rc:                              # RCn_MIN/TRIM/MAX/DZ [us] of ch1, ch3, ch4
    steering: {min_us: 1000, trim_us: 1500, max_us: 2000, dead_zone_us: 30}
    throttle: {min_us: 1000, trim_us: 1500, max_us: 2000, dead_zone_us: 30}
    lateral: {min_us: 1000, trim_us: 1500, max_us: 2000, dead_zone_us: 30}
  thrusters:                       # x, y [m] body FRD; angle_deg [deg] from x toward y; [N]
    - {x: 0.5, y: 0.12, angle_deg: -45.0, max_forward: 7.0, max_reverse: 7.0}    # motor 1
    - {x: -0.5, y: 0.12, angle_deg: 45.0, max_forward: 7.0, max_reverse: 7.0}    # motor 2
    - {x: -0.5, y: -0.12, angle_deg: -45.0, max_forward: 7.0, max_reverse: 7.0}  # motor 3
    - {x: 0.5, y: -0.12, angle_deg: 45.0, max_forward: 7.0, max_reverse: 7.0}    # motor 4

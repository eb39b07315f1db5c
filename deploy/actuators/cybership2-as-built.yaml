# CyberShip II's actuators as built (Marine Cybernetics Laboratory, NTNU): two main propellers
# aft, each with a rudder in its slipstream, and a bow tunnel thruster (Skjetne, Smogeli and
# Fossen 2004, the vessel file's source, describes this layout). Read by
# service.config.actuators; the schema is in that module.
#
# Where the numbers come from: the layout and the positions from the vessel's 1.255 m x 0.29 m
# hull; no thrust limits, rates or rudder lift for this model ship were found with this
# project's tools (searched 2026-12-20: code, docs and pages corpora for CyberShip II actuator
# data). The values below are chosen for a 23.8 kg, 1:70 model with hobby-grade motors and
# servos, and say so: a user with the real boat measures them (a bollard pull per motor, a
# step of the motor command, a rudder sweep) and writes their own file.
name: CyberShip II as built
source: layout after Skjetne, Smogeli, Fossen (IFAC CAMS 2004); values chosen, see the comments
hull: {length: 1.255, beam: 0.29}     # [m], as the vessel file's
actuators:
  - name: port_main
    type: propeller_rudder
    x: -0.55                          # [m] near the stern
    y: -0.08                          # [m] port
    max_forward: 2.0                  # [N] chosen: the paper's steady surge is below 2 N
    max_astern: 1.0                   # [N] chosen: a fixed-pitch propeller gives about half astern
    thrust_rate: 10.0                 # [N/s] chosen: 0.2 s from rest to full thrust
    angle_limit_deg: 35.0             # [deg] a common rudder limit
    angle_rate_deg: 300.0             # [deg/s] chosen: a hobby servo's 0.2 s per 60 deg
    lift_slope: 0.8                   # [1/rad] chosen: at 35 deg, half the thrust across
  - name: stbd_main
    type: propeller_rudder
    x: -0.55
    y: 0.08                           # [m] starboard
    max_forward: 2.0
    max_astern: 1.0
    thrust_rate: 10.0
    angle_limit_deg: 35.0
    angle_rate_deg: 300.0
    lift_slope: 0.8
  - name: bow_tunnel
    type: tunnel
    x: 0.45                           # [m] near the bow
    y: 0.0
    angle_deg: 90.0                   # [deg] positive thrust to starboard
    max_forward: 1.0                  # [N] chosen
    max_astern: 1.0                   # [N] a symmetric tunnel propeller
    thrust_rate: 10.0                 # [N/s] chosen
    speed_half: 0.3                   # [m/s] chosen: half its effect at 0.3 m/s ahead

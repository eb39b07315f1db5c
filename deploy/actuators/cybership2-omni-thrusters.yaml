# The four fixed thrusters of the vessel file's virtual omniX frame (deploy/vessels/cybership2.yaml,
# frame:) as an actuator file: the same hardware, for the service to allocate to itself and
# drive through ArduPilot's RC passthrough (deploy/ardupilot/paper-passthrough.yaml) instead of
# ArduPilot's omni mixer. Positions, directions and the +-7 N limits are the frame's; the thrust
# law is linear, as the frame's thrust_expo 0 (MOT_THST_EXPO 0); no spin-up, as MOT_SLEWRATE 0.
name: CyberShip II omniX thrusters
source: deploy/vessels/cybership2.yaml frame (a virtual layout, issue 12)
hull: {length: 1.255, beam: 0.29}     # [m]
actuators:
  - {name: motor1, type: propeller, x: 0.5, y: 0.12, angle_deg: -45.0, max_forward: 7.0,
     max_astern: 7.0, thrust_law: linear}   # front starboard, pushing forward-port
  - {name: motor2, type: propeller, x: -0.5, y: 0.12, angle_deg: 45.0, max_forward: 7.0,
     max_astern: 7.0, thrust_law: linear}   # aft starboard, forward-starboard
  - {name: motor3, type: propeller, x: -0.5, y: -0.12, angle_deg: -45.0, max_forward: 7.0,
     max_astern: 7.0, thrust_law: linear}   # aft port, forward-port
  - {name: motor4, type: propeller, x: 0.5, y: -0.12, angle_deg: 45.0, max_forward: 7.0,
     max_astern: 7.0, thrust_law: linear}   # front port, forward-starboard

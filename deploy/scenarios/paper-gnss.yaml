# The paper's scenario (deploy/scenarios/paper.yaml) as an RTK GNSS receiver, a dual-antenna
# heading and a gyro measure the boat: position at 10 Hz (1 cm), heading at 10 Hz (0.2 deg), both
# 50 ms late; yaw rate at 100 Hz (0.005 rad/s, a drifting bias); no u, v. The service's state
# estimator gives the law and the observer eta_hat and nu_hat.
#   - disturbance_noise: the filter carries its own disturbance (a random walk) and predicts
#     with it, not with the observer's b_hat. With b_hat as its input the filter and the
#     observer feed each other between the 10 Hz fixes and the loop diverges (docs/sensors.md).
#   - output_tau: each 10 Hz fix moves the filter's velocity estimate at once, and the paper's
#     C2 = 120 makes that a force step (1.29 N a tick); spread over 0.2 s it is 0.19.
#   - It meets the issue's chatter target (0.2 N a tick), not its 15 mm: 28.5 mm (docs/sensors.md,
#     with the trade-off of output_tau and what a velocity measurement would give).
name: paper-gnss
vessel: ../vessels/cybership2.yaml      # the truth; also the controller's nominal model here

guidance:
  # nominal_model: {vessel: ../vessels/cybership2_alt.yaml, scale: 1.0}   # to study mismatch
  gains:
    C1: [0.05, 0.05, 0.05]              # diagonal [1/s]
    C2: [120.0, 120.0, 120.0]           # diagonal
    K0: [2.0, 2.0, 2.0]                 # diagonal [1/s], as in the paper
  # Control rate [Hz] (the rate limits are computed when the file is loaded).
  rate: 100.0
  reference:                            # eq. 38: x_d = 4 sin(0.02 t), y_d = 2.5 (1 - cos(0.02 t)),
    type: ellipse                       #         psi_d = 0.02 t
    center: [0.0, 2.5]                  # [m]
    semi_axes: [4.0, 2.5]               # [m]
    rate: 0.02                          # [rad/s]
  initial_b_hat: [0.0, 0.0, 0.0]        # observer estimate at the start [N, N, N m]
  # Delayed link (issue 11): when the runtime knows when a state was sampled and when the
  # force will act, the law runs on the state predicted to that moment (nominal model, forces
  # already sent, b_hat held) and the observer on the sample times. On: without it the loop at
  # 100 Hz is unstable once the state is 30 ms old when its force acts (about 15 ms each way);
  # with it the linearised loop stays stable up to the clip, with the model right or 20 % off.
  # Lockstep (no delay) is the same run with it on or off, to the last bit.
  prediction:
    enabled: true
    max_horizon: 0.5                    # [s] longest prediction; longer ones are clipped
  # actuator_limits: {surge: 10.0, sway: 10.0, yaw: 5.0}   # [N, N, N m]; off in the paper
  estimator:                            # the EKF between the measurements and the law
    accel_noise: [0.01, 0.01, 0.01]     # [m/s^2, m/s^2, rad/s^2] per root second
    disturbance_noise: [3.0, 3.0, 3.0]  # [N, N, N m per root second] its own b (see the top)
    output_tau: 0.2                     # [s] corrections reach the law over this (see the top)

simulation:
  duration: 400.0                       # [s]
  initial_state:
    eta: [1.0, 1.0, 0.7853981633974483] # [m, m, rad]: (1 m, 1 m, pi/4)
    nu: [0.0, 0.0, 0.0]                 # [m/s, m/s, rad/s]
  disturbance:                          # b(t) of Section IV, as printed: A sin(w t + phase)
    - type: sinusoids
      bias: [1.3, -0.9, 0.0]            # [N, N, N m]
      terms:                            # [amplitude, omega [rad/s], phase [rad]]
        surge: [[2.0, 0.02, 0.0], [1.5, 0.1, 0.0]]
        sway: [[2.0, 0.02, -0.5235987755982988], [1.5, 0.3, 0.0]]          # phase -pi/6
        yaw: [[-1.0, 0.09, 1.0471975511965976], [-3.0, 0.01, 0.0], [-1.0, 0.01, 0.0]]  # +pi/3
  steady_window: [200.0, 400.0]         # [s]
  observer_after: 50.0                  # [s]
  # The SITL vehicle (python -m plant_sim serve / sitl):
  state_rate: 200.0                     # [Hz] ODOMETRY in real time (lockstep: one per tick)
  gcs_rate: 4.0                         # [Hz] ATTITUDE, LOCAL/GLOBAL_POSITION, SYS_STATUS
  setpoint_timeout: 0.5                 # [s] a setpoint older than this gives zero force
  origin: [63.4389, 10.3990]            # [deg] lat, lon of x = y = 0 (Trondheim fjord)

sensors:
  profile: gnss_imu                     # plant_sim.sensors: ideal, mocap or gnss_imu
  seed: 1

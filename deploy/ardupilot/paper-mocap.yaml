# The lab setup through ArduPilot (issue 20): deploy/ardupilot/paper-ardupilot.yaml with the
# lab's camera motion capture (the sensor model of deploy/scenarios/paper-mocap.yaml: x, y, psi
# at 100 Hz, 1 mm, 1 mm, 0.1 deg, 5 ms late, an occlusion of 0.5 s every 30 s on average) fed
# to ArduPilot's EKF as ExternalNav, GPS off, the EKF origin set by the lab
# (deploy/ardupilot/lab-extnav.parm; the runner appends it when sensors.profile is mocap).
# Through ArduPilot the service reads ArduPilot's EKF state (the EKF fuses the poses; the
# file's guidance.estimator is not used there); the direct SITL of this same file gives the
# service the poses and its estimator fuses them: the two are comparable.
#   python -m plant_sim sitl --autopilot ardupilot --scenario deploy/ardupilot/paper-mocap.yaml --out out/lab
#   python -m plant_sim sitl --scenario deploy/ardupilot/paper-mocap.yaml --out out/lab-direct
name: paper-mocap-ardupilot
vessel: ../vessels/cybership2.yaml      # the truth; also the controller's nominal model here

guidance:
  # nominal_model: {vessel: ../vessels/cybership2_alt.yaml, scale: 1.0}   # to study mismatch
  gains:
    C1: [0.05, 0.05, 0.05]              # diagonal [1/s]
    C2: [120.0, 120.0, 40.0]            # diagonal; yaw 40 (see the top)
    K0: [2.0, 2.0, 2.0]                 # diagonal [1/s]
  # Control rate [Hz]. With these gains the sampled loop is unstable below 21.8 Hz under
  # zero-order hold and below 45.3 Hz when the state is one sample old (computed from the
  # linearised loop when the file is loaded). 100 Hz keeps a 2.2x margin over the latter.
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
  actuator_limits: {surge: 5.5, sway: 5.5, yaw: 5.0}     # [N, N, N m] inside the frame (top)
  estimator:                            # as deploy/scenarios/paper-mocap.yaml's
    accel_noise: [0.003, 0.003, 0.006]  # [m/s^2, m/s^2, rad/s^2] per root second
    initial_sigma: [0.005, 0.005, 0.005, 0.01, 0.01, 0.01]   # [m, m, rad, m/s, m/s, rad/s]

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
  profile: mocap                        # plant_sim.sensors (the lab's cameras)
  seed: 1

# The paper's scenario (deploy/scenarios/paper.yaml) on a four-azimuth DP layout
# (deploy/actuators/four-azimuth-dp.yaml: 4 x 3 N, 90 deg/s, forbidden wash sectors), the law's
# force allocated each tick within the thrusters' limits and rates.
#
# Why the disturbance is halved: the paper's b(t) reaches 4.8 N surge, 4.4 N sway and 5.0 N m
# yaw at once (200-400 s), more than these thrusters give together while turning at 90 deg/s:
# with it the allocation falls short on 814 of the 20001 steady ticks and the tracking is
# 11.35 mm RMS against the ideal run's 6.51 mm (1.74x; the target is 1.5x; python
# bench/study_actuators.py). At half the amplitude, as here, it tracks as the ideal-actuator
# run of the same disturbance does (docs/actuators.md).
name: paper-four-azimuth
vessel: ../vessels/cybership2.yaml      # the truth; also the controller's nominal model here

guidance:
  # The law's force goes to these actuators through the service's allocation
  # (service.core.allocation); the hull gets what their commands make.
  actuators: ../actuators/four-azimuth-dp.yaml
  # nominal_model: {vessel: ../vessels/cybership2_alt.yaml, scale: 1.0}   # to study mismatch
  gains:
    C1: [0.05, 0.05, 0.05]              # diagonal [1/s]
    C2: [120.0, 120.0, 120.0]           # diagonal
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
  # actuator_limits: {surge: 10.0, sway: 10.0, yaw: 5.0}   # [N, N, N m]; off in the paper

simulation:
  duration: 400.0                       # [s]
  initial_state:
    eta: [1.0, 1.0, 0.7853981633974483] # [m, m, rad]: (1 m, 1 m, pi/4)
    nu: [0.0, 0.0, 0.0]                 # [m/s, m/s, rad/s]
  disturbance:                          # b(t) of Section IV at half its amplitude (see the top)
    - type: sinusoids
      bias: [0.65, -0.45, 0.0]          # [N, N, N m]
      terms:                            # [amplitude, omega [rad/s], phase [rad]]
        surge: [[1.0, 0.02, 0.0], [0.75, 0.1, 0.0]]
        sway: [[1.0, 0.02, -0.5235987755982988], [0.75, 0.3, 0.0]]          # phase -pi/6
        yaw: [[-0.5, 0.09, 1.0471975511965976], [-1.5, 0.01, 0.0], [-0.5, 0.01, 0.0]]  # +pi/3
  steady_window: [200.0, 400.0]         # [s]
  observer_after: 50.0                  # [s]
  # The SITL vehicle (python -m plant_sim serve / sitl):
  state_rate: 200.0                     # [Hz] ODOMETRY in real time (lockstep: one per tick)
  gcs_rate: 4.0                         # [Hz] ATTITUDE, LOCAL/GLOBAL_POSITION, SYS_STATUS
  setpoint_timeout: 0.5                 # [s] a setpoint older than this gives zero force
  origin: [63.4389, 10.3990]            # [deg] lat, lon of x = y = 0 (Trondheim fjord)

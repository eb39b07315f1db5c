# A four-azimuth dynamic-positioning layout on CyberShip II's hull, as lab DP models carry
# (NTNU's CSAD in MCSimPython has azimuth thrusters with thrust and turn-rate limits). Read by
# service.config.actuators. Values chosen for a 23.8 kg model (no published set for this hull):
# each thruster 3 N, turning 90 deg/s, never pointing where its wash runs along the hull into
# the other pair (the forward pair not pushing ahead, the aft pair not astern: 40 deg sectors).
name: four azimuths (DP)
source: layout after lab DP models; values chosen, see the comments
hull: {length: 1.255, beam: 0.29}     # [m]
actuators:
  - {name: fore_stbd, type: azimuth, x: 0.45, y: 0.1, angle_deg: 90.0, max_forward: 3.0,
     max_astern: 0.0, thrust_rate: 15.0, angle_rate_deg: 90.0, forbidden_deg: [[-20.0, 20.0]]}
  - {name: fore_port, type: azimuth, x: 0.45, y: -0.1, angle_deg: -90.0, max_forward: 3.0,
     max_astern: 0.0, thrust_rate: 15.0, angle_rate_deg: 90.0, forbidden_deg: [[-20.0, 20.0]]}
  - {name: aft_stbd, type: azimuth, x: -0.45, y: 0.1, angle_deg: 0.0, max_forward: 3.0,
     max_astern: 0.0, thrust_rate: 15.0, angle_rate_deg: 90.0, forbidden_deg: [[160.0, 200.0]]}
  - {name: aft_port, type: azimuth, x: -0.45, y: -0.1, angle_deg: 0.0, max_forward: 3.0,
     max_astern: 0.0, thrust_rate: 15.0, angle_rate_deg: 90.0, forbidden_deg: [[160.0, 200.0]]}

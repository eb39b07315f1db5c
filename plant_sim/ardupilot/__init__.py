"""CyberShip II as the physics of ArduPilot Rover SITL (issue 12).

``json_backend`` is the wire format of ArduPilot's JSON backend, ``physics`` the vessel behind
it (no I/O), ``server`` the UDP loop and ``cli`` the ``ardupilot-physics`` subcommand.
"""

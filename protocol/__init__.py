"""Wire contract shared by the guidance service and the SITL simulator.

Modules
-------
protocol.types
    Frozen value types (`VesselState`, `ForceSetpoint`, `GuidanceStatus`),
    their validity limits and `MessageRejected`.
protocol.mavlink
    The generated ``marine_guidance`` MAVLink 2 dialect and `open_link`.
protocol.mapping
    Conversion between MAVLink messages and the value types, with the frames.
protocol.signing
    MAVLink 2 signing that cannot be used to lock the controller out, key
    files, and ``python -m protocol.signing keygen FILE``.
protocol.generate
    ``python -m protocol.generate`` regenerates the dialect module from
    ``protocol/dialect/marine_guidance.xml``.
"""

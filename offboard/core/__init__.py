"""The pure core: geometry, features, camera model, extraction, control law, mixing, vehicle and scenario
types, config, MAVLink framing, the mission state machine and the control step. No I/O, no simulator."""

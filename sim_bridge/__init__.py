"""The built-in X4 vehicle: plant, sensors, renderer and (later) its MAVLink face."""

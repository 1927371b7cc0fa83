"""offboard: image-based visual servoing of a multirotor on parallel lines, over MAVLink."""

__version__ = "0.1.0"

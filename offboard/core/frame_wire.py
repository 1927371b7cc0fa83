"""The built-in sim's camera-stream frame header (docs/sim.md, *Camera*), defined once: the sim writes it
(:mod:`sim_bridge.camera_stream`), the app reads it (:func:`offboard.app.frames.camera_stream_frames`). The flight
code imports nothing from the sim, so the definition lives here.

32 bytes, little-endian: magic ``b"X4FR"``, version, format, seq, t_us (sim time of the pose), width, height,
length of the payload (``width * height * channels`` bytes, row-major)."""

from __future__ import annotations

import struct

HEADER = struct.Struct("<4sHHIQIII")
MAGIC = b"X4FR"
VERSION = 1
GRAY8, RGB8, BGR8 = 1, 2, 3
CHANNELS = {GRAY8: 1, RGB8: 3, BGR8: 3}

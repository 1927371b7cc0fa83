import math
import os

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.app import MAV_FRAME_BODY_FRD, AttitudeSample, OdometrySample, Telemetry, TelemetryListener


class _Samples(TelemetryListener):
    def __init__(self) -> None:
        self.samples = []

    def on_sample(self, sample, state):
        self.samples.append(sample)


def _message(msg, sysid=1, compid=1):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(mav)))


def test_quaternions_are_normalised_like_numpy_and_implausible_ones_rejected():
    """|q| by math.hypot on the message's floats: q / |q| as with np.linalg.norm, to rounding."""
    rng = np.random.default_rng(3)
    out = _Samples()
    tel = Telemetry((1, 1), out)
    for _ in range(100):
        q = (rng.normal(size=4) * rng.uniform(0.2, 0.7)).tolist()
        tel(_message(mavlink.MAVLink_attitude_quaternion_message(10, *q, 0.1, 0.2, 0.3)))
        tel(_message(mavlink.MAVLink_odometry_message(10_000, 1, MAV_FRAME_BODY_FRD, 0, 0, 0, q, 0, 0, 0, 0, 0, 0,
                                                      [math.nan] * 21, [math.nan] * 21, 0, 0, 0)))
        q32 = np.array(q, dtype=np.float32).astype(float)  # what the wire carries
        n = float(np.linalg.norm(q32))
        kinds = (AttitudeSample, OdometrySample) if 0.5 < n < 1.5 else ()
        assert [type(s) for s in out.samples] == list(kinds)
        for s in out.samples:
            np.testing.assert_allclose(s.q, q32 / n, rtol=1e-15, atol=1e-16)
        out.samples.clear()
    rejected = tel.rejected
    tel(_message(mavlink.MAVLink_attitude_quaternion_message(10, math.nan, 0, 0, 0, 0, 0, 0)))
    assert tel.rejected == rejected + 1 and not out.samples

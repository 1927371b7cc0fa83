import math
import os

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.app.telemetry import MAV_FRAME_BODY_FRD, Telemetry, TelemetryListener
from offboard.core.estimate import AttitudeSample, ImuSample, OdometrySample
from offboard.records.stamps import ms_to_s


class _Samples(TelemetryListener):
    def __init__(self) -> None:
        self.samples = []

    def on_sample(self, sample, state):
        self.samples.append(sample)


def _message(msg, sysid=1, compid=1):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(mav)))


def _attitude_and_odometry(tel: Telemetry, q: list[float]) -> None:
    """``q`` (not normalised) through the parser in an ATTITUDE_QUATERNION and an ODOMETRY."""
    tel(_message(mavlink.MAVLink_attitude_quaternion_message(10, *q, 0.1, 0.2, 0.3)))
    tel(_message(mavlink.MAVLink_odometry_message(10_000, 1, MAV_FRAME_BODY_FRD, 0, 0, 0, q, 0, 0, 0, 0, 0, 0,
                                                  [math.nan] * 21, [math.nan] * 21, 0, 0, 0)))


def test_quaternions_are_normalised_like_numpy_and_implausible_ones_rejected():
    """|q| by math.hypot on the message's floats: q / |q| as with np.linalg.norm, to rounding."""
    rng = np.random.default_rng(3)
    out = _Samples()
    tel = Telemetry((1, 1), out)
    for _ in range(100):
        q = (rng.normal(size=4) * rng.uniform(0.2, 0.7)).tolist()
        _attitude_and_odometry(tel, q)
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


def test_a_millisecond_stamp_is_the_same_float_as_its_instant_in_microseconds():
    """ATTITUDE_QUATERNION (time_boot_ms) and HIGHRES_IMU (time_usec) of one instant reach the EKF equal."""
    ms = np.arange(0, 200_000)
    assert all(ms_to_s(int(m)) == int(m) * 1000 * 1e-6 for m in ms[::7])
    assert sum(int(m) * 1e-3 != int(m) * 1000 * 1e-6 for m in ms[:3000]) > 300  # what ms * 1e-3 would give
    out = _Samples()
    tel = Telemetry((1, 1), out)
    for t_ms in (7, 9, 13, 14, 1236):  # ms * 1e-3 differs from us * 1e-6 at each of these
        tel(_message(mavlink.MAVLink_highres_imu_message(t_ms * 1000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                                         0b111111)))
        tel(_message(mavlink.MAVLink_attitude_quaternion_message(t_ms, 1, 0, 0, 0, 0, 0, 0)))
    imu = [x.t for x in out.samples if isinstance(x, ImuSample)]
    att = [x.t for x in out.samples if isinstance(x, AttitudeSample)]
    assert len(imu) == len(att) == 5 and imu == att


def test_the_unit_quaternion_is_numpys_division_bit_for_bit():
    """The samples' q / |q| is made per element in Python: the very floats of ``np.array(q) / |q|``."""
    rng = np.random.default_rng(8)
    out = _Samples()
    tel = Telemetry((1, 1), out)
    for _ in range(300):
        q = (rng.normal(size=4) * rng.uniform(0.3, 0.6)).tolist()
        _attitude_and_odometry(tel, q)
        q32 = np.array(q, dtype=np.float32).astype(float).tolist()
        n = math.hypot(*q32)
        for s in out.samples:
            assert s.q.dtype == np.float64 and s.q.tobytes() == (np.array(q32) / n).tobytes()
        out.samples.clear()


class _Texts(TelemetryListener):
    def __init__(self) -> None:
        self.texts: list[tuple[int, str]] = []

    def on_statustext(self, severity, text):
        self.texts.append((severity, text))


def test_an_autopilots_refusal_event_reaches_the_app_as_text():
    """PX4 (and the built-in sim) give refusal reasons as EVENT messages to a companion that sent no GCS heartbeat:
    the app's telemetry reads them as it reads STATUSTEXT; a packet whose CRC does not hold is not read."""
    from sim_bridge.mavlink_sim import SimServer
    from sim_bridge.simconfig import load_sim_config

    class _Transport:
        def __init__(self) -> None:
            self.sent: list[bytes] = []

        def sendto(self, data, addr=None):
            self.sent.append(bytes(data))

    server = SimServer(load_sim_config())
    server.api.transport = _Transport()
    server.gcs.transport = _Transport()
    server._statustext(2, "Arming denied: land mode")
    (data,) = server.api.transport.sent
    texts = _Texts()
    tel = Telemetry((1, 1), texts)
    (msg,) = mavlink.MAVLink(None).parse_buffer(data)
    tel(msg)
    assert texts.texts == [(2, "Arming denied: land mode")] and tel.statustext[-1] == "Arming denied: land mode"
    flipped = bytearray(data)
    flipped[12] ^= 0x01
    (bad,) = mavlink.MAVLink(None).parse_buffer(bytes(flipped))
    tel(bad)
    assert len(texts.texts) == 1

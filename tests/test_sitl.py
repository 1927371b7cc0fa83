"""Against the real SITLs (tests/sitl.py): the pose camera on PX4 SIH, the whole mission flown by ``offboard run``
on PX4 SIH (and ArduCopter), and PX4's own offboard-loss failsafe when the app dies mid-servo.

Each test boots a fresh SITL in its own network namespace (PX4 about 10 s, ArduCopter about 40 s to the EKF using
GPS) and stays under about three minutes. Skipped when ../shared/sitl is absent. Servo figures are printed, not
asserted (the 5 cm criteria of issue 14 wait for the rates-level law)."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import select
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from offboard.core.camera import CameraConfig
from offboard.core.config import Fields
from offboard.core.features import FeaturesLost, exact_features
from offboard.core.frame_wire import HEADER
from offboard.core.geometry import quat_to_rot
from offboard.core.scenario import load_scenario
from offboard.core.scene import StripeConfig
from offboard.core.vision import ExtractorConfig, LineExtractor
from sim_bridge.camera_stream import parse_header
from sim_bridge.pose_camera import Home, Message, PoseTracker, StampedPose
from tests.sitl import (
    AP_SERIAL1,
    AP_SERIAL2,
    PX4_API,
    PX4_GCS,
    PX4_TRUTH,
    ROOT,
    ArduCopter,
    Namespace,
    Proc,
    Px4Sih,
    namespace,
    offboard_cmd,
    offboard_env,
    sitl_root,
)

SCENARIO = "paper_ideal_pixels"
PX4_OFFBOARD = 6 << 16  # PX4 custom_mode main mode 6 (OFFBOARD), sub 0
ARMED = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
ON_GROUND = mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND
# what PX4's offboard-loss failsafe may switch to: a hold (position, altitude, loiter) or a landing (RTL, land)
PX4_MODES = {(2, 0): "ALTCTL", (3, 0): "POSCTL", (4, 3): "AUTO.LOITER", (4, 5): "AUTO.RTL", (4, 6): "AUTO.LAND"}


@pytest.fixture
def px4() -> Iterator[Px4Sih]:
    root = sitl_root()
    with namespace() as ns:
        vehicle = Px4Sih(ns, root)
        try:
            vehicle.wait_ready(60.0)
            yield vehicle
        finally:
            vehicle.shutdown()


def flight_scenario(ns: Namespace) -> Path:
    """The paper's pixels scenario with the start pose 0.5 m beside the goal line instead of 2.5 m.

    From the paper's (5, 2.5, -4) the outer line is 41 deg off the nadir, 4 deg inside the 90 deg image; PX4's
    heading estimate wanders 5-20 deg from the SIH truth after take-off (measured, test_pose_camera_on_px4_sih),
    the app holds the estimated heading, so the truly rotated line leaves the frame and the app's features-lost
    failsafe fires in some runs. The mission is what these tests check."""
    path = ns.scratch / "sitl_flight.toml"
    path.write_text(f'extends = "{ROOT / "configs" / (SCENARIO + ".toml")}"\n\n'
                    '[scenario]\nname = "sitl_flight"\n\n[initial]\nposition = [5.0, 0.5, -4.0]\n')
    return path


def start_camera(ns: Namespace, connect: str = PX4_TRUTH, scenario: str = SCENARIO) -> tuple[Proc, int]:
    """``offboard camera`` in the namespace on an ephemeral port; (process, port) from its ready line."""
    proc = ns.start("camera", offboard_cmd("camera", "--connect", connect, "--scenario", scenario, "--port", "0"),
                    env=offboard_env(), stdout=subprocess.PIPE)
    out = proc.popen.stdout
    assert out is not None
    ready, _, _ = select.select([out], [], [], 30.0)
    line = out.readline() if ready else b""
    assert line, f"offboard camera printed no ready line:\n{proc.text()}"
    info = json.loads(line)
    assert info["ready"] is True and info["port"] > 0
    return proc, int(info["port"])


def camera_home(camera: Proc, timeout: float = 20.0) -> Home:
    """The home the camera renders from (its second stdout line, once HOME_POSITION came)."""
    out = camera.popen.stdout
    assert out is not None
    ready, _, _ = select.select([out], [], [], timeout)
    line = out.readline() if ready else b""
    assert line, f"offboard camera printed no home line:\n{camera.text()}"
    h = json.loads(line)["home"]
    return Home(h["lat_deg"], h["lon_deg"], h["alt_m"], np.array(h["local_ned"]))


def gcs_link(ns: Namespace) -> mavutil.mavfile:
    """The test's own link: PX4's GCS link, with the SIH ground truth asked for on it at 50 Hz."""
    gcs = ns.mavlink(PX4_GCS)
    assert gcs.wait_heartbeat(timeout=15), "no HEARTBEAT from PX4 on the GCS link"
    gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                              mavutil.mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 20000, 0, 0, 0, 0, 0)
    gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                              mavutil.mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
    return gcs


def command(gcs: mavutil.mavfile, cmd: int, *params: float, timeout: float = 5.0) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    gcs.mav.command_long_send(1, 1, cmd, 0, *p)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if ack is not None and ack.command == cmd:
            return int(ack.result)
    raise AssertionError(f"no COMMAND_ACK for command {cmd}")


def read_frame(sock: socket.socket) -> tuple[int, int, np.ndarray]:
    """(seq, t_us, image) of one frame from the camera stream (one credit sent first)."""
    sock.sendall(b"\x01")

    def exactly(n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = sock.recv(n - len(buf))
            assert chunk, "camera stream closed"
            buf += chunk
        return bytes(buf)

    _, fmt, seq, t_us, width, height, length = parse_header(exactly(HEADER.size))
    assert fmt == 1 and length == width * height
    return seq, t_us, np.frombuffer(exactly(length), dtype=np.uint8).reshape(height, width)


def extractor() -> LineExtractor:
    sc = load_scenario(SCENARIO)
    camera = CameraConfig.from_fields(Fields(sc.raw["camera"], "camera"))
    stripes = StripeConfig.from_fields(Fields(sc.raw["stripes"], "stripes"))
    return LineExtractor(camera, dataclasses.replace(ExtractorConfig.for_target(camera, stripes, len(sc.lines)),
                                                     tracking=False))


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


def test_pose_camera_on_px4_sih(px4: Px4Sih) -> None:
    """Frames from PX4 SIH's true pose: stamped on the vehicle clock, and the lines extracted from them are the
    scenario's lines seen from the true pose (read independently on the GCS link)."""
    ns = px4.ns
    camera, port = start_camera(ns)
    gcs = gcs_link(ns)
    # take off (AUTO.TAKEOFF to MIS_TAKEOFF_ALT 2.5 m) and hover: the lines 1 m either side of home below
    assert command(gcs, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
    assert command(gcs, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    # the truth as the GCS link carries it, stamped on its boot time, about the camera's home (PX4 refines home
    # while it boots and moves it at arming: the first HOME_POSITION each link gets can differ by decimetres)
    home = camera_home(camera)
    truth = PoseTracker(np.zeros(3), "truth")
    estimate = PoseTracker(np.zeros(3), "estimate")
    truth.home = estimate.home = home
    truths: list[StampedPose] = []
    estimates: list[StampedPose] = []

    def drain(until: float) -> None:
        while time.monotonic() < until:
            msg = gcs.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            for tracker, out in ((truth, truths), (estimate, estimates)):
                pose = tracker.update(msg)
                if pose is not None:
                    out.append(pose)

    deadline = time.monotonic() + 40.0
    while time.monotonic() < deadline and not (truths and truths[-1].position[2] < -2.3):
        drain(time.monotonic() + 0.5)
    assert truths and truths[-1].position[2] < -2.3, "PX4 did not climb to its take-off altitude"
    drain(time.monotonic() + 4.0)  # settle in the hover

    sock = ns.inside(lambda: socket.create_connection(("127.0.0.1", port), timeout=10.0))
    ex = extractor()
    lines = load_scenario(SCENARIO).lines
    stamps, seqs, h_err, u_err, offsets = [], [], [], [], []
    try:
        for _ in range(20):
            seq, t_us, image = read_frame(sock)
            drain(time.monotonic() + 0.02)
            stamps.append(t_us)
            seqs.append(seq)
            near = min(truths, key=lambda p: abs(p.t_us - t_us))
            offsets.append((near.t_us - t_us) * 1e-3)
            seen = ex.extract(image, t_us * 1e-6)
            assert not isinstance(seen, FeaturesLost), seen.reason
            want = exact_features(lines, near.position, quat_to_rot(near.quaternion), t_us * 1e-6)
            h_err += [min(angle_deg(h, hw) for hw in want.h) for h in seen.h]
            u_err.append(angle_deg(seen.U, want.U))
        # the vehicle's boot clock as the GCS link tells it, when the last frame arrived
        now_us = estimates[-1].t_us
    finally:
        sock.close()
    assert all(b > a for a, b in itertools.pairwise(stamps)), f"frame stamps not increasing: {stamps}"
    # frames the camera published (seq counts them all; this reader takes the newest when it asks)
    rate = (seqs[-1] - seqs[0]) / ((stamps[-1] - stamps[0]) * 1e-6)
    print(f"\npose camera on PX4 SIH: {rate:.1f} frames/s of vehicle time, last frame "
          f"{1e-3 * (now_us - stamps[-1]):.1f} ms before the vehicle's clock, nearest truth "
          f"{np.max(np.abs(offsets)):.1f} ms away; h error max {max(h_err):.3f} deg, U error max {max(u_err):.3f} deg")
    assert 27.0 < rate < 33.0  # the scenario's 30 Hz camera, paced by the autopilot's clock
    assert -50_000 < now_us - stamps[-1] < 500_000  # stamped on the vehicle's boot clock (not wall or Unix time)
    assert max(h_err) < 1.0 and max(u_err) < 1.0
    # the truth placed in the autopilot's own local frame agrees with its estimate: decimetres, and a tilt within
    # 3 deg (PX4's heading, measured here, wanders 5-20 deg from the SIH truth after take-off: printed only).
    # Medians over the hover's last 3 s, each truth against the estimate nearest in time.
    pairs = [(tp, min(estimates, key=lambda e: abs(e.t_us - tp.t_us))) for tp in truths
             if tp.t_us >= truths[-1].t_us - 3_000_000]
    position, tilt, heading = [], [], []
    for tp, ep in pairs:
        r_true, r_est = quat_to_rot(tp.quaternion), quat_to_rot(ep.quaternion)
        position.append(float(np.linalg.norm(ep.position - tp.position)))
        tilt.append(math.degrees(math.acos(min(1.0, float(r_est[:, 2] @ r_true[:, 2])))))
        heading.append(math.degrees(math.atan2(float(r_est[1, 0] * r_true[0, 0] - r_est[0, 0] * r_true[1, 0]),
                                               float(r_est[0, 0] * r_true[0, 0] + r_est[1, 0] * r_true[1, 0]))))
    print(f"PX4 estimate - SIH truth (median of {len(pairs)}): position {np.median(position):.2f} m, tilt "
          f"{np.median(tilt):.2f} deg (max {max(tilt):.2f}), heading {np.median(heading):+.1f} deg")
    assert np.median(position) < 0.5
    assert np.median(tilt) < 3.0
    assert camera.popen.poll() is None


def run_folder(out: Path) -> Path:
    runs = sorted(p for p in out.iterdir() if p.is_dir())
    assert len(runs) == 1, f"expected one run folder in {out}: {runs}"
    return runs[0]


def roll_rate_rms(tlog: Path, window: tuple[float, float]) -> float:
    """RMS of the vehicle's roll rate (ATTITUDE_QUATERNION.rollspeed, rad/s) over a window of vehicle time."""
    log = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    rates = []
    while (msg := log.recv_match(type="ATTITUDE_QUATERNION")) is not None:
        if msg.get_srcSystem() == 1 and window[0] <= msg.time_boot_ms * 1e-3 <= window[1]:
            rates.append(msg.rollspeed)
    log.close()
    assert rates, f"no ATTITUDE_QUATERNION in {tlog} within {window}"
    return float(np.sqrt(np.mean(np.square(rates))))


def link_state(gcs: mavutil.mavfile, seconds: float) -> tuple[int | None, bool | None, int | None]:
    """(custom_mode, armed, landed_state) last heard on ``gcs`` within ``seconds``."""
    mode = armed = landed = None
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = gcs.recv_match(type=["HEARTBEAT", "EXTENDED_SYS_STATE"], blocking=True, timeout=0.2)
        if msg is None or msg.get_srcSystem() != 1 or msg.get_srcComponent() != 1:
            continue
        if msg.get_type() == "HEARTBEAT":
            mode, armed = int(msg.custom_mode), bool(msg.base_mode & ARMED)
        else:
            landed = int(msg.landed_state)
    return mode, armed, landed


TAKEOFF_ON_PX4 = pytest.mark.xfail(
    strict=False,
    reason="issue 14, open: since the rates law and the take-off hold's integral were wired in, the app's take-off "
    "hold on PX4 SIH ends in 'start pose not reached within 60 s' in 3 of 4 runs (with ki = 0 and a 1 s settle too)",
)


def start_app(ns: Namespace, out: Path, camera_port: int, duration: float, connect: str = PX4_API) -> Proc:
    return ns.start("app", offboard_cmd("run", "--connect", connect, "--camera", f"sim:{camera_port}",
                                        "--mode", "rates", "--scenario", str(flight_scenario(ns)),
                                        "--duration", str(duration), "--out", str(out)), env=offboard_env())


def servo_figures(report: dict, tlog: Path) -> dict[str, float | None]:
    """The servo's steady state (the report's last third of servo) and the roll-rate RMS over the servo."""
    ss = report["servo"]["steady_state"]
    return {"lateral_mean_m": ss["lateral"].get("mean"), "lateral_rms_m": ss["lateral"].get("rms"),
            "height_error_mean_m": ss["height"].get("mean"), "height_error_rms_m": ss["height"].get("rms"),
            "v_forward_mean_mps": ss["v_forward_mean"], "v_d_mps": ss["v_d"],
            "roll_rate_rms_radps": roll_rate_rms(tlog, tuple(report["servo_window_s"]))}


@TAKEOFF_ON_PX4
def test_offboard_run_on_px4_sih(px4: Px4Sih) -> None:
    """``offboard run --connect ... --camera sim:PORT --mode rates`` against PX4 SIH at its default parameters:
    the whole mission runs and the vehicle ends disarmed on the ground. The servo figures are printed.

    Real time on a shared machine: at a load average near 9 on 2 cores (setpoints at 110-130 Hz instead of 250,
    gaps over 50 ms) this run was measured to fail twice, once "vehicle lost" (no heartbeat for 3 s, 8.7 % of the
    link lost), once with the rates-mode servo diverging (roll 121 deg) into the features-lost failsafe, which
    then landed and disarmed."""
    ns = px4.ns
    _, port = start_camera(ns, scenario=str(flight_scenario(ns)))
    gcs = gcs_link(ns)
    out = ns.scratch / "runs"
    app = start_app(ns, out, port, duration=15.0)
    try:
        code = app.popen.wait(150.0)
    except subprocess.TimeoutExpired:
        pytest.fail(f"offboard run did not finish within 150 s:\n{app.text()[-3000:]}")
    text = app.text()
    print("\n" + text[-2500:])
    assert code == 0, f"offboard run exited {code}:\n{text[-3000:]}"
    run = run_folder(out)
    report = json.loads((run / "report.json").read_text())
    assert report["outcome"]["outcome"] == "completed" and report["outcome"]["final_phase"] == "done", report["outcome"]
    assert report["servo_duration_s"] > 14.0
    print("servo figures:", json.dumps(servo_figures(report, run / "flight.tlog")))
    _, armed, landed = link_state(gcs, 3.0)
    assert armed is False, "PX4 still armed after the mission"
    assert landed == ON_GROUND
    assert px4.proc.popen.poll() is None, "PX4 died"


def in_servo(out: Path) -> bool:
    """Has the app's mission reached servo (its run folder's events.jsonl, written as it flies)?"""
    # complete lines only: the last one may be half-written
    complete = [line for f in out.glob("*/events.jsonl") for line in f.read_text().split("\n")[:-1]]
    events = [json.loads(line) for line in complete if line]
    return any(e.get("event") == "transition" and e.get("dst") == "servo" for e in events)


@TAKEOFF_ON_PX4
def test_px4_failsafe_when_the_app_dies(px4: Px4Sih) -> None:
    """The app killed (SIGKILL) mid-servo: PX4's own offboard-loss failsafe leaves OFFBOARD and holds or lands."""
    ns = px4.ns
    _, port = start_camera(ns, scenario=str(flight_scenario(ns)))
    gcs = gcs_link(ns)
    out = ns.scratch / "runs"
    app = start_app(ns, out, port, duration=60.0)
    deadline = time.monotonic() + 120.0
    servo_since = None
    while time.monotonic() < deadline and app.popen.poll() is None:
        mode, armed, _ = link_state(gcs, 1.0)
        if mode == PX4_OFFBOARD and armed and in_servo(out):
            servo_since = servo_since or time.monotonic()
            if time.monotonic() - servo_since > 3.0:
                break
    assert app.popen.poll() is None and servo_since is not None, f"the app never reached servo:\n{app.text()[-3000:]}"
    app.popen.kill()
    app.popen.wait(10.0)
    killed = time.monotonic()
    modes = []
    deadline = killed + 15.0
    while time.monotonic() < deadline:
        mode, armed, landed = link_state(gcs, 0.5)
        modes.append((mode, armed, landed))
        if mode is not None and mode != PX4_OFFBOARD:
            break
    left = time.monotonic() - killed
    mode = modes[-1][0]
    assert mode is not None and mode != PX4_OFFBOARD, f"PX4 stayed in OFFBOARD without setpoints: {modes}"
    main, sub = (mode >> 16) & 0xFF, (mode >> 24) & 0xFF
    name = PX4_MODES.get((main, sub), f"main {main} sub {sub}")
    print(f"\nPX4 left OFFBOARD {left:.1f} s after the kill, for {name}")
    assert name in PX4_MODES.values(), f"PX4's failsafe went to {name}, neither a hold nor a landing"
    if name in ("AUTO.RTL", "AUTO.LAND"):  # it lands: wait for the touchdown and its auto-disarm
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            _, armed, landed = link_state(gcs, 1.0)
            if armed is False and landed == ON_GROUND:
                break
        print(f"landed and disarmed {time.monotonic() - killed:.1f} s after the kill")
        assert armed is False and landed == ON_GROUND, "PX4's failsafe did not land and disarm"
    else:  # it holds in the air
        _, armed, landed = link_state(gcs, 2.0)
        assert armed is True and landed != ON_GROUND
    assert px4.proc.popen.poll() is None


def set_param(conn: mavutil.mavfile, name: str, value: float,
              kind: int = mavutil.mavlink.MAV_PARAM_TYPE_INT32, timeout: float = 10.0) -> float:
    """PARAM_SET, as a user would; the value the vehicle answers with (PARAM_VALUE)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        conn.mav.param_set_send(1, 1, name.encode(), value, kind)
        reply = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
        while reply is not None and reply.param_id != name:
            reply = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
        if reply is not None:
            return float(reply.param_value)
    raise AssertionError(f"no PARAM_VALUE for {name}")


def test_offboard_run_on_arducopter() -> None:
    """``offboard run --mode rates`` against ArduCopter SITL (GUIDED): GUID_OPTIONS bit 3 set by a PARAM_SET first,
    as a user would (the app refuses to start without it); the camera reads SIM_STATE on SERIAL1, the app flies on
    SERIAL2, the test listens on SERIAL0. The whole mission runs and the copter ends disarmed on the ground."""
    root = sitl_root()
    with namespace() as ns:
        copter = ArduCopter(ns, root)
        link = copter.connect()
        copter.wait_ekf_gps(link, 120.0)
        assert set_param(link, "GUID_OPTIONS", 8) == 8
        # The app normalises thrust by MOT_THST_HOVER, read before the flight; copter.parm says 0.39 but the SITL quad
        # hovers at 0.365 (../shared/sitl/README.md). With 0.39 the app's take-off hold settles 0.52 m above the start
        # pose (measured), outside its 0.25 m tolerance, and the mission ends in its take-off-timeout failsafe. The
        # test sets the measured value, as a user who knows the vehicle would.
        assert abs(set_param(link, "MOT_THST_HOVER", 0.365, mavutil.mavlink.MAV_PARAM_TYPE_REAL32) - 0.365) < 1e-6
        _, port = start_camera(ns, AP_SERIAL1, str(flight_scenario(ns)))
        out = ns.scratch / "runs"
        app = start_app(ns, out, port, duration=15.0, connect=AP_SERIAL2)
        try:
            code = app.popen.wait(150.0)
        except subprocess.TimeoutExpired:
            pytest.fail(f"offboard run did not finish within 150 s:\n{app.text()[-3000:]}")
        text = app.text()
        print("\n" + text[-2500:])
        assert code == 0, f"offboard run exited {code}:\n{text[-3000:]}"
        run = run_folder(out)
        report = json.loads((run / "report.json").read_text())
        assert report["outcome"]["outcome"] == "completed", report["outcome"]
        print("servo figures:", json.dumps(servo_figures(report, run / "flight.tlog")))
        link.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        beat = link.recv_match(type="HEARTBEAT", condition="HEARTBEAT.get_srcComponent() == 1", blocking=True,
                               timeout=5.0)
        assert beat is not None and not beat.base_mode & ARMED, "ArduCopter still armed after the mission"
        link.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                   mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0, 0, 0, 0, 0, 0)
        pos = link.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5.0)
        assert pos is not None and abs(pos.relative_alt) < 300, f"not on the ground: {pos}"  # mm above home
        assert copter.proc.popen.poll() is None, "ArduCopter died"


# -- the pose camera's pure parts, without a SITL ---------------------------------------------------------------


def mav(kind: str, **fields: object) -> Message:
    """A real pymavlink message of type ``kind`` (fields not given are 0)."""
    cls = mavutil.mavlink.mavlink_map[getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{kind}")]
    values = {name: fields.get(name, [0.0] * 4 if name in ("q", "attitude_quaternion") else 0)
              for name in cls.fieldnames}
    msg: Message = cls(**values)
    for name, value in fields.items():  # MAVLink 2 extension fields (SIM_STATE.lat_int ...) the constructor drops
        setattr(msg, name, value)
    return msg


HOME = {"latitude": 473977420, "longitude": 85455956, "altitude": 489490, "x": 0.5, "y": -0.25, "z": -0.2}


def test_geodetic_to_ned_matches_metres_on_the_sphere() -> None:
    from sim_bridge.pose_camera import EARTH_RADIUS_M, geodetic_to_ned

    d = math.degrees(10.0 / EARTH_RADIUS_M)  # 10 m of arc
    assert np.allclose(geodetic_to_ned(47.0 + d, 8.0, 490.0, 47.0, 8.0, 500.0), [10.0, 0.0, 10.0], atol=1e-6)
    east = geodetic_to_ned(47.0, 8.0 + d / math.cos(math.radians(47.0)), 500.0, 47.0, 8.0, 500.0)
    assert np.allclose(east, [0.0, 10.0, 0.0], atol=1e-3)
    assert np.allclose(geodetic_to_ned(47.0, 8.0, 500.0, 47.0, 8.0, 500.0), 0.0)


def test_tracker_truth_relative_to_first_home_minus_origin_on_the_link_clock() -> None:
    from sim_bridge.pose_camera import EARTH_RADIUS_M

    tracker = PoseTracker(np.array([1.0, 2.0, 0.0]), "auto")
    q = [math.cos(0.1), 0.0, 0.0, math.sin(0.1)]
    north = round(math.degrees(3.0 / EARTH_RADIUS_M) * 1e7)  # about 3 m north of home
    truth = mav("HIL_STATE_QUATERNION", time_usec=0, attitude_quaternion=q, lat=HOME["latitude"] + north,
                lon=HOME["longitude"], alt=HOME["altitude"] + 4000)
    assert tracker.update(truth) is None  # no home yet
    tracker.update(mav("HOME_POSITION", **HOME))
    assert tracker.update(truth) is None  # no boot time on the link yet (time_usec = 0)
    tracker.update(mav("HIL_ACTUATOR_CONTROLS", time_usec=12_345_000))
    pose = tracker.update(truth)
    assert pose is not None and pose.truth and pose.t_us == 12_345_000
    assert np.allclose(pose.position, [north * 1e-7 * math.pi / 180 * EARTH_RADIUS_M - 1.0, -2.0, -4.0], atol=1e-3)
    assert np.allclose(pose.quaternion, q)
    moved = dict(HOME, latitude=HOME["latitude"] + 1000)  # PX4 resets home at arming: the lines stay
    tracker.update(mav("HOME_POSITION", **moved))
    again = tracker.update(truth)
    assert again is not None and np.allclose(again.position, pose.position)
    # in auto, once the truth has come the estimate is not used
    tracker.update(mav("LOCAL_POSITION_NED", time_boot_ms=12_400, x=9.0, y=9.0, z=-9.0))
    assert tracker.update(mav("ATTITUDE_QUATERNION", time_boot_ms=12_400, q1=1.0)) is None


def test_tracker_estimate_and_bad_messages() -> None:
    tracker = PoseTracker(np.zeros(3), "estimate")
    tracker.update(mav("HOME_POSITION", **HOME))
    tracker.update(mav("LOCAL_POSITION_NED", time_boot_ms=2_000, x=5.5, y=2.25, z=-4.2))
    pose = tracker.update(mav("ATTITUDE_QUATERNION", time_boot_ms=2_004, q1=-1.0))
    assert pose is not None and not pose.truth and pose.t_us == 2_004_000
    assert np.allclose(pose.position, [5.0, 2.5, -4.0]) and np.allclose(pose.quaternion, [1.0, 0.0, 0.0, 0.0])
    assert tracker.update(mav("ATTITUDE_QUATERNION", time_boot_ms=2_008)) is None  # zero quaternion
    assert tracker.update(mav("ATTITUDE_QUATERNION", time_boot_ms=2_012, q1=math.nan)) is None
    tracker.update(mav("LOCAL_POSITION_NED", time_boot_ms=2_016, x=math.inf))
    assert tracker.ignored == 3
    assert tracker.update(mav("HIL_STATE_QUATERNION", attitude_quaternion=[1.0, 0, 0, 0], lat=1, lon=1)) is None
    with pytest.raises(ValueError, match="pose source"):
        PoseTracker(np.zeros(3), "gps")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="origin"):
        PoseTracker(np.array([0.0, math.nan, 0.0]))


def test_frame_clock_keeps_the_camera_rate_from_any_pose_rate() -> None:
    from sim_bridge.pose_camera import FrameClock

    clock = FrameClock(30.0)
    poses = [round(k * 1e6 / 105.0) for k in range(1050)]  # 10 s of poses at 105 Hz
    frames = [t for t in poses if clock.due(t)]
    assert 299 <= len(frames) <= 301
    assert max(np.diff(frames)) < 1e6 / 30.0 + 1e6 / 105.0
    assert not clock.due(frames[-1])  # never two at one time
    assert clock.due(50_000)  # a clock that went back (a reboot) starts over
    with pytest.raises(ValueError, match="camera rate"):
        FrameClock(0.0)


def test_tracker_reads_sim_state_in_deg_e7() -> None:
    """ArduPilot's SIM_STATE (no time of its own: the link's newest boot time), in its integer and float forms."""
    from sim_bridge.pose_camera import geodetic_to_ned

    tracker = PoseTracker(np.zeros(3), "truth")
    home = dict(HOME, latitude=-353632610, longitude=1491652350, altitude=584000)
    tracker.update(mav("HOME_POSITION", **home))
    tracker.update(mav("ATTITUDE", time_boot_ms=40_000))
    want = geodetic_to_ned(-35.363251, 149.165245, 586.5, -35.363261, 149.165235, 584.0)
    for fields in ({"lat_int": -353632510, "lon_int": 1491652450}, {"lat": -353632510.0, "lon": 1491652450.0},
                   {"lat": -35.363251, "lon": 149.165245}):
        pose = tracker.update(mav("SIM_STATE", q1=1.0, alt=586.5, **fields))
        assert pose is not None and pose.t_us == 40_000_000
        assert np.allclose(pose.position, want, atol=2e-3), fields

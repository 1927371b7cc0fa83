"""``offboard fly`` and ``offboard run``: the app flying a scenario, against the built-in simulator or any autopilot.

``fly`` reads top to bottom like a MAVSDK example: start the simulator process (``python -m sim_bridge``,
lockstep by default) → build the app's settings from the scenario and ``configs/link.toml`` → features from
the sim's camera stream through the extractor → the IBVS controller and the EKF → ``run_app`` (wait for the
vehicle, request streams, stream setpoints, OFFBOARD, arm, take off, servo, leave) → figures and report of
the run folder. Everything else lives in the modules it names.
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import select
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from offboard.core.config import ConfigError, Fields, load_toml, resolve_config
from offboard.core.scenario import Scenario, load_scenario

if TYPE_CHECKING:
    from collections.abc import AsyncIterable, AsyncIterator

    from estimator.telemetry import EkfTelemetryEstimator
    from offboard.app.flight_record import RunSummary
    from offboard.app.frames import FrameResult
    from offboard.app.settings import AppSettings
    from offboard.app.timesync import TimesyncSource
    from offboard.core.control import IbvsController
    from offboard.core.rates_law import RatesController
    from offboard.core.vision import LineExtractor

HOST = "127.0.0.1"
LOCKSTEP_WATCHDOG_S = 3.0  # s of wall time without telemetry before a failsafe, in lockstep
FLY_LOCKSTEP_LEAD = 1  # blocks the lockstep sim runs ahead of the app's answers (docs/sim.md, Clock)


def free_udp_port() -> int:
    """A UDP port on loopback that nothing is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def launch_simulator(cmd: list[str], stderr: Any, timeout: float, cwd: Path | None = None
                     ) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    """Start a ``python -m sim_bridge`` command line and wait up to ``timeout`` s for its ready line (the JSON
    object it prints on stdout: ports, clock, ...). Returns the process and that object, empty if the sim
    exited or said nothing in time (the caller stops it and says why)."""
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=stderr, text=True)
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        ready, _, _ = select.select([proc.stdout], [], [], 0.5)
        if ready:
            line = proc.stdout.readline()
            if not line:
                break
            if line.startswith("{"):
                return proc, json.loads(line)
    return proc, {}


def stop_simulator(proc: subprocess.Popen[str] | None, wait: float = 10.0) -> None:
    """SIGTERM (the sim stops cleanly and flushes), SIGKILL if it has not exited after ``wait`` s."""
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(wait)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def split_cpus(cpus: set[int]) -> tuple[set[int], set[int]] | None:
    """CPUs for the simulator and for the app, apart: the sim the lowest-numbered one, the app the others; None
    with fewer than two."""
    if len(cpus) < 2:
        return None
    first, *rest = sorted(cpus)
    return {first}, set(rest)


def pin_apart(sim_pid: int) -> set[int] | None:
    """Pin every thread of the process ``sim_pid`` and the calling thread (the app's event loop, and the threads it
    starts later: the extractor's) to separate CPUs (:func:`split_cpus` of the caller's). In lockstep the two
    processes hand each 4 ms block to each other; kept apart, each keeps its caches and neither is migrated, which
    takes about a tenth off the CPU both spend per sim second (docs/sim.md). Returns the caller's CPUs before, to
    hand back to :func:`unpin`; None (nothing changed) off Linux, with one CPU, or where the system refuses."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    own = os.sched_getaffinity(0)
    split = split_cpus(own)
    if split is None:
        return None
    sim_cpus, app_cpus = split
    try:
        for tid in os.listdir(f"/proc/{sim_pid}/task"):
            os.sched_setaffinity(int(tid), sim_cpus)
        os.sched_setaffinity(0, app_cpus)
    except OSError:  # the sim gone, or a sandbox that forbids it: run unpinned
        os.sched_setaffinity(0, own)
        return None
    return own


def unpin(before: set[int] | None) -> None:
    """Give the calling thread back the CPUs :func:`pin_apart` took from it."""
    if before is not None:
        os.sched_setaffinity(0, before)


@dataclass
class SimulatorProcess:
    """The built-in X4 (``python -m sim_bridge``) as a child process; its stderr goes to ``log_path``."""

    scenario: str
    lockstep: bool = True
    speed: float = 1.0
    sensors: str = "ideal"  # "ideal" (true state) or "model" (IMU/attitude/velocity sensor models)
    camera: str = "auto"
    api_port: int = 14540  # where the sim sends the offboard API link (the app listens here)
    gcs_port: int = 14550  # QGroundControl's port: a GCS on this machine sees the flight too
    truth_port: int = 14560
    log_path: Path | None = None
    lockstep_timeout: float | None = None  # wall s the lockstep sim waits for a setpoint (None: its config's)
    lockstep_lead: int | None = None  # 0 or 1 (None: its config's [sim_link] lockstep_lead)
    cpus_apart: bool = False  # while it runs: the sim and the calling thread on separate CPUs (pin_apart)
    key_file: Path | None = None  # MAVLink 2 signing key file for the sim (--key)
    proc: subprocess.Popen[str] | None = None
    info: dict[str, Any] = field(default_factory=dict)
    cpus_before: set[int] | None = None  # the calling thread's CPUs while pinned apart (None: not pinned)

    def command(self, python: tuple[str, ...] = ()) -> list[str]:
        """The child's command line; ``python`` adds interpreter options (e.g. ``-m cProfile -o FILE``)."""
        ports = f"api={self.api_port},api_local=0,gcs={self.gcs_port},gcs_local=0,truth={self.truth_port},camera=0"
        cmd = [sys.executable, *python, "-m", "sim_bridge", "--scenario", self.scenario, "--ports", ports,
               "--sensors", self.sensors, "--camera", self.camera]  # fmt: skip
        if self.key_file is not None:
            cmd += ["--key", str(self.key_file)]
        if not self.lockstep:
            return [*cmd, "--speed", str(self.speed)]
        timeout = [] if self.lockstep_timeout is None else ["--lockstep-timeout", str(self.lockstep_timeout)]
        lead = [] if self.lockstep_lead is None else ["--lockstep-lead", str(self.lockstep_lead)]
        return [*cmd, "--lockstep", *timeout, *lead]

    def start(self, timeout: float = 60.0, python: tuple[str, ...] = ()) -> dict[str, Any]:
        err = open(self.log_path, "w") if self.log_path else subprocess.DEVNULL  # closed in stop()
        self._err = err
        self.proc, self.info = launch_simulator(self.command(python), err, timeout)
        if not self.info.get("ready"):
            self.stop()
            where = f" (see {self.log_path})" if self.log_path else ""
            raise RuntimeError(f"the simulator did not start{where}")
        self.cpus_before = pin_apart(self.proc.pid) if self.cpus_apart else None
        return self.info

    def stop(self) -> None:
        unpin(self.cpus_before)
        self.cpus_before = None
        stop_simulator(self.proc)
        err = getattr(self, "_err", None)
        if err not in (None, subprocess.DEVNULL):
            err.close()

    def __enter__(self) -> SimulatorProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def pixel_feature_source(sc: Scenario, camera_port: int) -> AsyncIterator[FrameResult]:
    """Frames from the sim's camera stream through the line extractor, in a worker thread."""
    from offboard.app.frames import camera_stream_frames, extract_in_thread, extractor_function

    extractor = _extractor(sc)
    size = (extractor.camera.width, extractor.camera.height)
    return extract_in_thread(camera_stream_frames(HOST, camera_port, max_size=size), extractor_function(extractor))


def live_feature_source(sc: Scenario, camera: str, latency: float = 0.0) -> TimesyncSource[FrameResult]:
    """A live camera (device index or URL) on the TIMESYNC vehicle clock, through the line extractor.

    The returned source runs TIMESYNC on the app's link (``run_app`` calls its ``attach_link``).
    """
    from offboard.app.camera_sources import parse_source, videocapture_frames
    from offboard.app.frames import extract_in_thread, extractor_function
    from offboard.app.timesync import TimesyncEstimator, TimesyncSource, VehicleClock, frame_clock, synced_frames

    if not latency >= 0.0:
        raise ConfigError(f"--camera-latency {latency!r}: must be >= 0 s")
    sync = TimesyncEstimator()
    frames = videocapture_frames(parse_source(camera), clock=frame_clock(VehicleClock(sync)), latency=latency)
    return TimesyncSource(extract_in_thread(synced_frames(frames), extractor_function(_extractor(sc))), sync)


def _extractor(sc: Scenario) -> LineExtractor:
    """The line extractor for the scenario's [camera], [stripes] and target."""
    from offboard.core.camera import CameraConfig
    from offboard.core.scene import StripeConfig
    from offboard.core.vision import ExtractorConfig, LineExtractor

    where = f"{sc.path}: "
    camera = CameraConfig.from_fields(Fields(sc.raw.get("camera", {}), "camera", where))
    stripes = StripeConfig.from_fields(Fields(sc.raw.get("stripes", {}), "stripes", where))
    return LineExtractor(camera, ExtractorConfig.for_target(camera, stripes, len(sc.lines)))


def make_estimator(kind: str, sc: Scenario) -> EkfTelemetryEstimator | None:
    """``telemetry``: the autopilot's own estimate passed through; ``ekf``: our EKF on the raw telemetry."""
    if kind == "telemetry":
        return None
    from estimator.config import EstimatorConfig
    from estimator.telemetry import EkfTelemetryEstimator

    f = Fields(sc.raw.get("estimator", {}), "estimator", f"{sc.path}: ")
    return EkfTelemetryEstimator(EstimatorConfig.from_fields(f, gravity=sc.vehicle.gravity))


def app_settings(sc: Scenario, connect: str, mode: str, clock: str, duration: float | None, records: Path,
                 link_config: str = "link", **overrides: Any) -> AppSettings:
    """The app's settings: ``configs/link.toml`` ([link], [app], [failsafe]) with the scenario's vehicle."""
    from offboard.app.link import parse_endpoint
    from offboard.app.settings import AppSettings

    link_path = resolve_config(link_config, what="link config")
    data = {**load_toml(sc.path), **load_toml(link_path)}
    settings = AppSettings.from_config(data, str(link_path), clock=clock, records_dir=records,
                                       config_sources=(str(sc.path), str(link_path)), **overrides)
    setpoints = dataclasses.replace(settings.setpoints, mode=mode,
                                    torque_group=200 if mode == "torque" else settings.setpoints.torque_group)
    mission = settings.mission
    if duration is not None:
        mission = dataclasses.replace(mission, servo_duration=duration)
    if clock == "lockstep":
        # The lockstep vehicle waits for our setpoints, so a wall-clock gap in its telemetry is this
        # process being slow (a loaded machine), not a lost link: give the wall-clock watchdog slack. (The
        # features watchdog runs on vehicle time in lockstep: it needs none.)
        mission = dataclasses.replace(mission, telemetry_timeout=max(mission.telemetry_timeout, LOCKSTEP_WATCHDOG_S))
    parse_endpoint(connect, loopback_only=settings.link.loopback_only)  # refused before a run folder exists
    link = dataclasses.replace(settings.link, connect=connect)
    return dataclasses.replace(settings, setpoints=setpoints, mission=mission, link=link)


def _controller(sc: Scenario, settings: AppSettings) -> IbvsController | RatesController:
    """The servo law ``settings.controller_law`` names (``[app] law``): the rates-level law with the scenario's
    ``[rates_gains]``, or the torque law with its ``[gains]``."""
    if settings.controller_law == "rates":
        from offboard.core.rates_law import RatesController, rates_gains

        return RatesController(rates_gains(sc), sc.control_target(), sc.model())
    from offboard.core.control import IbvsController

    return IbvsController(sc.gains, sc.control_target(), sc.model())


def _finish(summary: RunSummary, sc: Scenario) -> int:
    """Figures and report of the run folder; one paragraph on stdout."""
    from offboard.analysis.flightplots import plot_run
    from offboard.analysis.report import flight_report, format_report
    from offboard.records.reader import load_run

    print(f"outcome: {summary.outcome} ({summary.reason})")
    if summary.run_dir is None:
        return 0 if summary.ok else 1
    run = load_run(summary.run_dir)
    figures = plot_run(run, summary.run_dir)
    report = flight_report(run)
    (Path(summary.run_dir) / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    print(format_report(report))
    print(f"run folder: {summary.run_dir} (figures: {', '.join(p.name for p in figures.values())})")
    return 0 if summary.ok else 1


def run_key_file() -> tuple[Path, bytes]:
    """A fresh signing key for one ``offboard fly``, in a temp file of mode 0600 for the sim (the caller removes
    it); the app keeps the bytes."""
    from offboard.core.keys import write_key

    fd, name = tempfile.mkstemp(prefix="offboard-", suffix=".key")  # mode 0600
    os.close(fd)
    key = secrets.token_bytes(32)
    write_key(name, key, force=True)
    return Path(name), key


def fly(scenario: str, *, mode: str = "rates", estimator: str = "ekf", lockstep: bool = True, speed: float = 1.0,
        duration: float | None = None, records: Path = Path("runs"), api_port: int | None = None,
        status: bool = True, lockstep_lead: int = FLY_LOCKSTEP_LEAD, cpus: str = "apart", signing: bool = True) -> int:
    """Start the built-in simulator, fly ``scenario`` from its camera, write the run folder and figures. ``cpus``
    ``"apart"``: in lockstep, the sim and the app on separate CPUs (:func:`pin_apart`); ``"shared"``: as the system
    schedules them. ``signing``: the sim and the app sign with a key made for this run (:func:`run_key_file`,
    removed at the end)."""
    key_file, key = run_key_file() if signing else (None, None)
    try:
        return _fly(scenario, mode, estimator, lockstep, speed, duration, records, api_port, status, lockstep_lead,
                    cpus, key_file, key)
    finally:
        if key_file is not None:
            key_file.unlink(missing_ok=True)


def _fly(scenario: str, mode: str, estimator: str, lockstep: bool, speed: float, duration: float | None,
         records: Path, api_port: int | None, status: bool, lockstep_lead: int, cpus: str, key_file: Path | None,
         key: bytes | None) -> int:
    from offboard.app.app import run_app, run_event_loop
    from offboard.app.signing import KeyedSource

    sc = load_scenario(scenario)
    if "camera" not in sc.raw:
        raise ConfigError(f"{sc.path}: no [camera] table: `offboard fly` flies from pixels "
                          "(try paper_ideal_pixels or paper_perturbed_pixels)")
    records.mkdir(parents=True, exist_ok=True)
    port = free_udp_port() if api_port == 0 else (api_port or 14540)
    sim = SimulatorProcess(str(sc.path), lockstep=lockstep, speed=speed,
                           sensors="model" if estimator == "ekf" else "ideal", api_port=port,
                           log_path=records / f"sim-{sc.name}.log", lockstep_lead=lockstep_lead,
                           cpus_apart=lockstep and cpus == "apart", key_file=key_file)
    settings = app_settings(sc, f"udpin:{HOST}:{port}", mode, "lockstep" if lockstep else "wall", duration, records,
                            status=status)
    print(f"offboard fly: {sc.name} ({sc.description}); {mode} setpoints, estimator {estimator}, "
          f"{'lockstep' if lockstep else f'real time x{speed}'}{', signed' if key else ', unsigned'}")
    with sim:
        assert sim.proc is not None  # started by the with
        pinned = "" if sim.cpus_before is None else \
            f"; sim on CPU {sorted(os.sched_getaffinity(sim.proc.pid))}, app on CPU {sorted(os.sched_getaffinity(0))}"
        print(f"simulator up: API link on udp {port}, GCS on udp {sim.gcs_port}, "
              f"camera on tcp {sim.info['ports']['camera']}{pinned}")
        features = pixel_feature_source(sc, sim.info["ports"]["camera"])
        summary = run_event_loop(run_app(settings, controller=_controller(sc, settings),
                                      feature_source=features if key is None else KeyedSource(features, key),
                                      estimator=make_estimator(estimator, sc)))
    return _finish(summary, sc)


def run(connect: str, camera: str, scenario: str, *, mode: str = "rates", estimator: str = "ekf",
        duration: float | None = None, records: Path = Path("runs"), link_config: str = "link",
        camera_latency: float = 0.0, key_file: str | None = None, setup_signing: bool = False,
        allow_unsigned: bool = False) -> int:
    """Fly against any autopilot at ``connect``, with features from ``camera``.

    ``camera``: ``sim:PORT`` (the built-in simulator's camera stream on loopback), a video file (read through
    OpenCV VideoCapture, paced at its own frame times from the vehicle time 0), or a live device index / URL:
    its frames are stamped at arrival on the vehicle clock that TIMESYNC on the app's link measures
    (:mod:`offboard.app.timesync`), minus ``camera_latency`` s; frames before the first reply are dropped.

    ``key_file``: sign with that key and accept only the vehicle's packets signed with it; ``setup_signing``: first
    send the key to the vehicle (SETUP_SIGNING, in clear: a trusted link only). Without a key the run refuses a
    vehicle that signs (rc 2) unless ``allow_unsigned``; with one, a vehicle that does not sign (rc 2).
    """
    from offboard.app.app import run_app, run_event_loop
    from offboard.app.camera_sources import check_source, is_file, parse_source, videocapture_frames
    from offboard.app.frames import extract_in_thread, extractor_function
    from offboard.app.signing import KeyedSource, provision, vehicle_signs
    from offboard.core.keys import load_key

    key = None if key_file is None else load_key(key_file)
    if setup_signing and key is None:
        raise ConfigError("--setup-signing needs the key to send: --key FILE")
    sc = load_scenario(scenario)
    settings = app_settings(sc, connect, mode, "wall", duration, records, link_config)
    features: AsyncIterable[FrameResult]
    if camera.startswith("sim:"):
        port = camera.split(":", 1)[1]
        if not (port.isdigit() and 0 < int(port) <= 65535):
            raise ConfigError(f"--camera {camera!r}: expected sim:PORT with a port number 1..65535")
        features = pixel_feature_source(sc, int(port))
    else:
        source = parse_source(camera)
        check_source(source)
        if is_file(source):
            extractor = _extractor(sc)
            features = extract_in_thread(videocapture_frames(camera, realtime=True), extractor_function(extractor))
        else:
            features = live_feature_source(sc, camera, camera_latency)
    wait = settings.mission.vehicle_timeout
    if setup_signing:
        assert key is not None
        failed = run_event_loop(provision(settings.link, key, wait))
        if failed is not None:
            print(f"offboard run: --setup-signing: {failed}", file=sys.stderr)
            return 1
        print("offboard run: the vehicle signs with the key now")
    elif key is not None or not allow_unsigned:
        signs = run_event_loop(vehicle_signs(settings.link, wait))
        if key is None and signs:
            print(f"offboard run: the vehicle on {connect} signs its packets and no --key was given: refusing to fly "
                  "unsigned (--key FILE, or --allow-unsigned)", file=sys.stderr)
            return 2
        if key is not None and signs is False:
            print(f"offboard run: the vehicle on {connect} does not sign its packets: it would ignore ours and we "
                  "its (give it the key with --setup-signing over a trusted link)", file=sys.stderr)
            return 2
    if key is not None:
        features = KeyedSource(features, key)
    summary = run_event_loop(run_app(settings, controller=_controller(sc, settings), feature_source=features,
                                  estimator=make_estimator(estimator, sc)))
    return _finish(summary, sc)


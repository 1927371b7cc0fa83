"""Closed-loop lockstep speed of ``offboard fly``: real-time factor, where the wall time goes, latency.

    python benchmarks/bench_closed_loop.py                       # 5 s of servo, paper_ideal_pixels, EKF
    python benchmarks/bench_closed_loop.py --servo 10 --no-profile
    python benchmarks/bench_closed_loop.py --scenario paper_perturbed_pixels --estimator telemetry
    python benchmarks/bench_closed_loop.py --no-profile --timers          # the app's CPU per 4 ms block
    python benchmarks/bench_closed_loop.py --no-profile --chain           # a frame's way through the app
    python benchmarks/bench_closed_loop.py --no-profile --speed 1         # real time instead of lockstep
    python benchmarks/bench_closed_loop.py --servo 8 --no-profile --lockstep-lead 1  # sim a block ahead
    python benchmarks/bench_closed_loop.py --servo 8 --no-profile --scenario paper_ideal_pixels_latency

With the paper's ideal camera (no latency) each frame's features act in the block of its exposure, so every
frame is a serial render -> stream -> extract chain that the sim and the app both wait for; with a camera
latency (``[camera] exposure_latency_s``, 20 ms in paper_ideal_pixels_latency) the frame is extracted while
the flight goes on (the sim still renders it in the block of its exposure).

What it runs is ``offboard fly`` (offboard/cli/fly.py) piece by piece: the built-in simulator as a child
process in lockstep (``SimulatorProcess``), the app's settings (``app_settings``, clock "lockstep"),
features from the sim's camera stream through the extractor (``pixel_feature_source``), the IBVS
controller, the estimator (``make_estimator``) and ``offboard.app.app.run_app``; no figures or report.

Figures:

- RTF: sim seconds of servo per wall second of servo (from the run folder: the servo window of
  ``control.csv``, the sim and wall stamps of the frames in ``frames.csv``), and over the whole flight
  (take-off, servo and landing: the vehicle's first to last end-of-step marker in the tlog);
- latency frame -> setpoint (the app's ``RunSummary.latency_frame_ms``: from the arrival of a camera
  frame in the app to the ``sendto`` of the first setpoint computed from its features, extraction
  included) and telemetry -> setpoint (``latency_telemetry_ms``);
- where the wall time goes: the app's event loop under cProfile in this process (the extractor's
  worker thread is not in it: its time is the frames' ``extract_ms``), and the sim under cProfile
  (``python -m cProfile -m sim_bridge``; it writes its profile when it exits on SIGTERM), both as
  the top functions by own time and a few named totals (render, physics step, MAVLink send).

``--no-profile`` runs without cProfile (profiling slows both processes down by 1.3-2x); RTF and
latency should be quoted from such a run. The app runs on uvloop's event loop where it is installed, as
``offboard fly`` does (``offboard.app.app.run_event_loop``), except under cProfile (asyncio's own loop: the
profile sees its select and callbacks). ``--timers`` (with ``--no-profile``) times the app's own work per
lockstep block with the thread's CPU clock around the named pieces (exclusive: a piece's time excludes the pieces it
calls), and the event-loop thread's CPU time as a whole (the rest is the event loop itself). ``--chain`` (with
``--no-profile``) stamps each frame's way through the app in wall time (``FrameChain``: socket read, handoff to
the extraction thread, extraction, wake-up back to the event loop, answer), for the frames a marker waited for;
with 2 cores the handoff and the wake-up are mostly waits for the GIL and a core. ``--speed X``
runs the sim in real time x X (the app on its wall-clock control loop) instead of lockstep. ``--lockstep-lead N``
(0 or 1; default ``offboard fly``'s) lets the sim run N blocks ahead of the app's answers (docs/sim.md, Clock).
``--cpus shared`` leaves the two processes to the scheduler instead of pinning them apart as ``offboard fly`` does.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import csv
import io
import itertools
import json
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from offboard.cli.fly import (  # noqa: E402
    FLY_LOCKSTEP_LEAD,
    HOST,
    SimulatorProcess,
    _controller,
    app_settings,
    free_udp_port,
    make_estimator,
    pixel_feature_source,
)
from offboard.core.scenario import load_scenario  # noqa: E402
from offboard.records.stamps import ms_to_s  # noqa: E402
from offboard.records.writer import LINK_OUT, read_tlog  # noqa: E402


class ProfiledSimulator(SimulatorProcess):
    """``SimulatorProcess`` whose child runs under cProfile (``profile_path``) when given one."""

    profile_path: Path | None = None

    def start(self, timeout: float = 60.0) -> dict:
        if self.profile_path is None:
            return super().start(timeout)
        return super().start(timeout, python=("-m", "cProfile", "-o", str(self.profile_path)))


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def servo_rtf(run_dir: Path) -> tuple[float, float, float]:
    """(sim s, wall s, RTF) of the servo window, from control.csv phases and frames.csv stamps."""
    t_servo = [float(r["t"]) for r in _csv(run_dir / "control.csv") if r["phase"] == "servo"]
    frames = [(float(r["t"]), float(r["t_wall"])) for r in _csv(run_dir / "frames.csv")]
    if not t_servo or not frames:
        return float("nan"), float("nan"), float("nan")
    t0, t1 = min(t_servo), max(t_servo)
    inside = [(t, w) for t, w in frames if t0 <= t <= t1]
    if len(inside) < 2:
        return float("nan"), float("nan"), float("nan")
    sim = inside[-1][0] - inside[0][0]
    wall = inside[-1][1] - inside[0][1]
    return sim, wall, sim / wall


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system, all threads) another process has used so far (Linux ``/proc``; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def lockstep_markers(run_dir: Path) -> tuple[list[tuple[float, float]], list[float]]:
    """The vehicle's end-of-step markers (SYSTEM_TIME from the vehicle) as (sim s, the app's receive time; in
    lockstep the tlog's receive time is the dispatch time), and the CAMERA_TRIGGER stamps (sim s), from the tlog."""
    markers, triggers = [], []
    for t_rx, link, m in read_tlog(run_dir / "flight.tlog"):
        if link == LINK_OUT:
            continue
        if m.get_type() == "SYSTEM_TIME":
            markers.append((ms_to_s(m.time_boot_ms), t_rx))
        elif m.get_type() == "CAMERA_TRIGGER":
            triggers.append(m.time_usec * 1e-6)
    return markers, triggers


def run_rtf(markers: list[tuple[float, float]]) -> tuple[float, float, float]:
    """(sim s, wall s, RTF) of the vehicle's whole run as the app saw it: first to last marker (take-off, servo,
    landing; not the processes' start-up and shutdown)."""
    if len(markers) < 2:
        return float("nan"), float("nan"), float("nan")
    (ta, wa), (tb, wb) = markers[0], markers[-1]
    return tb - ta, wb - wa, (tb - ta) / (wb - wa)


def block_times(run_dir: Path, markers: list[tuple[float, float]], triggers: list[float]) -> dict[str, float]:
    """Wall time of the servo's 4 ms lockstep blocks: the interval between the app's receipt of two consecutive
    end-of-step markers (:func:`lockstep_markers`), in three kinds: blocks in which a frame was announced
    (CAMERA_TRIGGER; the sim renders it), the block after each (its marker is dispatched once the frame's features
    are in) and the others. Mean ms per kind (and the others' median), and the share of the servo's wall time the
    first two took."""
    t_servo = [float(r["t"]) for r in _csv(run_dir / "control.csv") if r["phase"] == "servo"]
    if not t_servo:
        return {}
    t0, t1 = min(t_servo), max(t_servo)
    markers = [(t, w) for t, w in markers if t0 <= t <= t1]
    kinds: dict[str, list[float]] = {"frame": [], "after": [], "other": []}
    j = 0
    previous = "other"
    triggers.sort()
    for (ta, wa), (tb, wb) in itertools.pairwise(markers):
        while j < len(triggers) and triggers[j] <= ta + 1e-9:
            j += 1
        framed = j < len(triggers) and triggers[j] <= tb + 1e-9
        kind = "frame" if framed else "after" if previous == "frame" else "other"
        kinds[kind].append((wb - wa) * 1e3)
        previous = kind
    if not all(kinds.values()):
        return {}
    total = sum(sum(v) for v in kinds.values())
    return {"frame_block_ms_mean": float(np.mean(kinds["frame"])),
            "after_block_ms_mean": float(np.mean(kinds["after"])),
            "other_block_ms_mean": float(np.mean(kinds["other"])),
            "other_block_ms_median": float(np.median(kinds["other"])),
            "frame_blocks_wall_share": (sum(kinds["frame"]) + sum(kinds["after"])) / total}


def _top(stats: pstats.Stats, n: int, title: str, sort: str = "tottime") -> str:
    out = io.StringIO()
    stats.stream = out
    print(f"--- {title}: top {n} by {sort} ---", file=out)
    stats.sort_stats(sort).print_stats(n)
    lines = [ln for ln in out.getvalue().splitlines() if ln.strip()]
    keep = [ln for ln in lines if "ncalls" in ln or ln.startswith("---") or ln.lstrip()[:1].isdigit()]
    return "\n".join(keep)


def _cum(stats: pstats.Stats, needles: dict[str, tuple[str, str]]) -> dict[str, tuple[int, float]]:
    """Cumulative (calls, s) of functions named by (file suffix, function name)."""
    out = {}
    for label, (suffix, fn) in needles.items():
        calls, cum = 0, 0.0
        for (file, _line, name), (cc, _nc, _tt, ct, _callers) in stats.stats.items():
            if name == fn and file.endswith(suffix):
                calls += cc
                cum += ct
        out[label] = (calls, cum)
    return out


SIM_NEEDLES = {
    "render (frame_source)": ("renderer.py", "source"),
    "  Renderer._shade": ("renderer.py", "_shade"),
    "  Renderer._sensor": ("renderer.py", "_sensor"),
    "camera publish (pack + copy)": ("camera_stream.py", "publish"),
    "physics Vehicle.step": ("vehicle.py", "step"),
    "sensor models": ("sensors.py", "step"),
    "telemetry _publish (all)": ("mavlink_sim.py", "_publish"),
    "  _send_stream": ("mavlink_sim.py", "_send_stream"),
    "  _send_truth": ("mavlink_sim.py", "_send_truth"),
    "  Link.send (pack + sendto)": ("mavlink_sim.py", "send"),
    "lockstep wait (idle)": ("mavlink_sim.py", "_lockstep_wait"),
    "input Link.received": ("mavlink_sim.py", "received"),
    "event loop select (idle)": ("selectors.py", "select"),
}
APP_NEEDLES = {
    "event loop select (idle)": ("selectors.py", "select"),
    "link _feed (parse + dispatch)": ("offboard/app/link.py", "_feed"),
    "  pymavlink parse_buffer": ("ardupilotmega.py", "parse_buffer"),
    "  EKF _run_step (per sample)": ("estimator/ekf.py", "_run_step"),
    "control step (offboard/core/step.py)": ("offboard/core/step.py", "step"),
    "  IbvsController.update": ("offboard/core/control.py", "update"),
    "link send (encode + sendto)": ("offboard/app/link.py", "send"),
    "  socket sendto": ("~", "<method 'sendto' of '_socket.socket' objects>"),
    "records (Recorder.packet)": ("offboard/records/writer.py", "packet"),
}


class Timers:
    """Exclusive CPU time (``time.thread_time``: the calling thread's, so preemption by the sim and the other
    processes on the machine is not counted) of wrapped methods; a nested wrapped call is charged to its own
    label."""

    def __init__(self) -> None:
        self.total: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._stack: list[float] = []  # per active call: time spent in wrapped children

    def wrap(self, owner: type, name: str, label: str) -> None:
        fn = getattr(owner, name)
        timers = self
        self.total.setdefault(label, 0.0)
        self.calls.setdefault(label, 0)

        def timed(*args, **kwargs):
            t0 = time.thread_time()
            timers._stack.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.thread_time() - t0
                child = timers._stack.pop()
                timers.total[label] += dt - child
                timers.calls[label] += 1
                if timers._stack:
                    timers._stack[-1] += dt

        setattr(owner, name, timed)


def install_timers(estimator: object) -> Timers:
    from offboard.app import app, link
    from offboard.core import step
    from offboard.records import writer as records

    t = Timers()
    t.wrap(link.MavLink, "_feed", "parse + dispatch (link._feed, Telemetry)")
    if estimator is not None:
        t.wrap(type(estimator), "handle", "EKF handle (not the app's)")
        t.wrap(type(estimator), "estimate", "EKF estimate (not the app's)")
    t.wrap(app.OffboardApp, "mission_step", "mission step")
    t.wrap(app.OffboardApp, "control_step", "control step bookkeeping (app)")
    t.wrap(step.ControlStep, "step", "control law + setpoint (ControlStep.step)")
    t.wrap(link.MavLink, "send", "setpoint encode + send (MavLink.send)")
    for name in ("__call__", "packet", "control", "frame", "event"):  # the link calls the recorder: __call__
        t.wrap(records.RunRecorder, name, "records (RunRecorder)")
    t.wrap(app.OffboardApp, "status_line", "status line")
    return t


class FrameChain:
    """Wall stamps (``time.perf_counter``) of each frame's way through the app, per camera ``seq``: its first
    and last bytes read (``_CameraProtocol``), the extractor's start and end (worker thread), its features in
    the event loop (``LockstepClock.on_features``), the marker that waits for it held (``on_step_marker``) and the
    first send after its features are in (the setpoint of that marker)."""

    STAGES = (
        ("frame read (first byte -> last)", "first_byte", "complete"),
        ("handoff to the worker (-> extractor starts)", "complete", "extract_start"),
        ("extraction (not the app's)", "extract_start", "extract_end"),
        ("wake-up back (-> features in the loop)", "extract_end", "in_loop"),
        ("features in the loop -> setpoint sent", "in_loop", "sent"),
        ("marker held -> setpoint sent", "held", "sent"),
    )

    def __init__(self) -> None:
        self.stamps: dict[int, dict[str, float]] = {}
        self._reading_since = 0.0  # when the frame being read began to arrive
        self._waiting: int | None = None  # seq whose features are in, before the send that follows them

    def _stamp(self, seq: int, name: str) -> None:
        self.stamps.setdefault(seq, {}).setdefault(name, time.perf_counter())

    def install(self) -> None:
        from offboard.app import clock, frames, link

        chain = self
        buffer_updated = frames._CameraProtocol.buffer_updated

        def timed_buffer_updated(protocol, nbytes):
            if protocol._frame is None and protocol._pos == 0:  # the first bytes of a frame (its header)
                chain._reading_since = time.perf_counter()
            queued = protocol.frames.qsize()
            buffer_updated(protocol, nbytes)
            if protocol.frames.qsize() > queued and isinstance(protocol.frames._queue[-1], frames.CameraFrame):
                seq = protocol.frames._queue[-1].seq
                chain.stamps.setdefault(seq, {})["first_byte"] = chain._reading_since
                chain._stamp(seq, "complete")

        frames._CameraProtocol.buffer_updated = timed_buffer_updated
        extractor_function = frames.extractor_function

        def timed_extractor_function(extractor):
            extract = extractor_function(extractor)

            def timed(frame):
                chain._stamp(frame.seq, "extract_start")
                try:
                    return extract(frame)
                finally:
                    chain._stamp(frame.seq, "extract_end")

            return timed

        frames.extractor_function = timed_extractor_function  # pixel_feature_source imports it when called
        on_features, on_step_marker = clock.LockstepClock.on_features, clock.LockstepClock.on_step_marker

        def timed_on_features(c, result):
            if result.seq is not None:
                chain._stamp(result.seq, "in_loop")
                chain._waiting = result.seq
            on_features(c, result)

        def timed_on_step_marker(c, t):
            on_step_marker(c, t)
            if c.schedule.waits():
                chain._stamp(c.schedule._triggers[0][0], "held")

        clock.LockstepClock.on_features = timed_on_features
        clock.LockstepClock.on_step_marker = timed_on_step_marker
        send = link.MavLink.send

        def timed_send(lk, msg):
            send(lk, msg)
            if chain._waiting is not None:
                chain._stamp(chain._waiting, "sent")
                chain._waiting = None

        link.MavLink.send = timed_send

    def report(self) -> dict[str, float]:
        out = {}
        print("\n=== the frame chain in the app, per frame (wall ms, frames whose marker waited) ===")
        for label, a, b in self.STAGES:
            v = [(d[b] - d[a]) * 1e3 for d in self.stamps.values() if a in d and b in d and "held" in d]
            if v:
                print(f"  {label:46s} p50 {np.median(v):6.3f}  p90 {np.percentile(v, 90):6.3f}  mean {np.mean(v):6.3f}"
                      f"  ({len(v)} frames)")
                out[f"chain_{a}_to_{b}_ms_p50"] = float(np.median(v))
        return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="paper_ideal_pixels")
    ap.add_argument("--servo", type=float, default=5.0, help="servo seconds (sim time)")
    ap.add_argument("--mode", default="rates", choices=("rates", "torque"))
    ap.add_argument("--estimator", default="ekf", choices=("ekf", "telemetry"))
    ap.add_argument("--no-profile", action="store_true", help="no cProfile (quote RTF and latency from this)")
    ap.add_argument("--profile", default="both", choices=("both", "app", "sim"), help="which process to profile")
    ap.add_argument("--sort", default="tottime", choices=("tottime", "cumulative"), help="order of the top lists")
    ap.add_argument("--top", type=int, default=18)
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--timers", action="store_true", help="time the app's pieces per lockstep block (unprofiled)")
    ap.add_argument("--chain", action="store_true", help="stamp each frame's way through the app (unprofiled)")
    ap.add_argument("--speed", type=float, help="real time x SPEED instead of lockstep")
    ap.add_argument("--cpus", choices=("apart", "shared"), default="apart",
                    help="lockstep: sim and app pinned to separate CPUs, as offboard fly (default), or not")
    ap.add_argument("--lockstep-lead", type=int, choices=(0, 1), default=FLY_LOCKSTEP_LEAD,
                    help=f"blocks the sim runs ahead of the app's answers (default {FLY_LOCKSTEP_LEAD}: offboard fly)")
    args = ap.parse_args()

    sc = load_scenario(args.scenario)
    tmp = Path(tempfile.mkdtemp(prefix="bench_closed_loop-"))
    port = free_udp_port()
    lockstep = args.speed is None
    sim = ProfiledSimulator(str(sc.path), lockstep=lockstep, speed=args.speed or 1.0,
                            sensors="model" if args.estimator == "ekf" else "ideal",
                            api_port=port, gcs_port=free_udp_port(), truth_port=free_udp_port(),
                            log_path=tmp / "sim.log", lockstep_lead=args.lockstep_lead,
                            cpus_apart=lockstep and args.cpus == "apart")
    sim.profile_path = None if args.no_profile or args.profile == "app" else tmp / "sim.prof"
    settings = app_settings(sc, f"udpin:{HOST}:{port}", args.mode, "lockstep" if lockstep else "wall", args.servo,
                            tmp, status=False)
    prof = None if args.no_profile or args.profile == "sim" else cProfile.Profile()
    estimator = make_estimator(args.estimator, sc)
    timers = install_timers(estimator) if args.timers and prof is None else None
    chain = FrameChain() if args.chain and prof is None else None
    if chain is not None:
        chain.install()
    with sim:
        pinned = sim.cpus_before is not None
        features = pixel_feature_source(sc, sim.info["ports"]["camera"])
        from offboard.app.app import run_app, run_event_loop

        coro = run_app(settings, controller=_controller(sc, settings), feature_source=features, estimator=estimator)
        t0 = time.perf_counter()
        cpu0 = time.thread_time()
        app_cpu0, sim_cpu0 = time.process_time(), process_cpu_s(sim.proc.pid)
        if prof is not None:
            prof.enable()
        # as offboard fly runs (uvloop where installed); under cProfile asyncio's own loop, whose select and
        # callbacks the profile can see (uvloop's are C code)
        summary = run_event_loop(coro) if prof is None else asyncio.run(coro)
        if prof is not None:
            prof.disable()
        cpu = time.thread_time() - cpu0
        wall = time.perf_counter() - t0
        app_cpu, sim_cpu = time.process_time() - app_cpu0, process_cpu_s(sim.proc.pid) - sim_cpu0
    print(f"outcome: {summary.outcome} ({summary.reason}); run folder {summary.run_dir}")
    sim_s, servo_wall, rtf = servo_rtf(Path(summary.run_dir)) if summary.run_dir else (np.nan, np.nan, np.nan)
    ex = [float(r["extract_ms"]) for r in _csv(Path(summary.run_dir) / "frames.csv") if r["extract_ms"]]
    markers, triggers = lockstep_markers(Path(summary.run_dir)) if summary.run_dir else ([], [])
    run_sim, run_wall, run_rtf_ = run_rtf(markers)
    lf, lt = summary.latency_frame_ms, summary.latency_telemetry_ms
    figures = {
        "scenario": sc.name, "profiled": not args.no_profile, "servo_sim_s": sim_s, "servo_wall_s": servo_wall,
        "rtf_servo": rtf, "run_sim_s": run_sim, "run_wall_s": run_wall, "rtf_run": run_rtf_, "app_wall_s": wall,
        "control_steps": summary.control_steps, "frames": summary.frames, "features_lost": summary.features_lost,
        "frame_triggers": summary.frame_triggers, "frames_not_due": summary.frames_not_due,
        "frames_dropped": summary.frame_triggers - summary.frames - summary.frames_not_due,
        "frame_wait_timeouts": summary.frame_wait_timeouts, "lockstep": lockstep, "speed": args.speed,
        "lockstep_lead": args.lockstep_lead if lockstep else None, "cpus_pinned_apart": pinned,
        "app_thread_cpu_ms_per_step": cpu / summary.control_steps * 1e3 if summary.control_steps else None,
        "latency_frame_ms": lf, "latency_telemetry_ms": lt,
        "extract_ms_p50": float(np.median(ex)) if ex else None,
        "extract_ms_p99": float(np.percentile(ex, 99)) if ex else None,
        "load_average": os.getloadavg()[0],
    }  # fmt: skip
    print(f"servo: {sim_s:.2f} sim s in {servo_wall:.2f} wall s -> RTF {rtf:.2f}"
          f"{'  (profiled: slower than unprofiled)' if prof else ''}")
    print(f"whole flight (take-off, servo, landing): {run_sim:.2f} sim s in {run_wall:.2f} wall s -> RTF "
          f"{run_rtf_:.2f} (the app ran {wall:.2f} wall s, start-up and shutdown included); servo "
          f"{summary.servo_time:.2f} s, {summary.control_steps} control steps, {summary.frames} frames "
          f"({summary.features_lost} without features)")
    print(f"frames: {summary.frame_triggers} announced by the sim, {summary.frames} extracted and used, "
          f"{summary.frames_not_due} not due by the end of the run, "
          f"{summary.frame_triggers - summary.frames - summary.frames_not_due} dropped, "
          f"{summary.frame_wait_timeouts} lockstep waits timed out")
    blocks = block_times(Path(summary.run_dir), markers, triggers) if summary.run_dir and lockstep else {}
    figures.update(blocks)
    if blocks:
        print(f"servo blocks (ms): with a frame {blocks['frame_block_ms_mean']:.2f}, the one after "
              f"{blocks['after_block_ms_mean']:.2f}, the others {blocks['other_block_ms_mean']:.2f} (median "
              f"{blocks['other_block_ms_median']:.2f}); the first two take "
              f"{100 * blocks['frame_blocks_wall_share']:.0f} % of the servo's wall time")
    for name, d in (("frame -> setpoint", lf), ("telemetry -> setpoint", lt)):
        if d:
            print(f"latency {name}: " + ", ".join(f"{k} {v:.2f}" for k, v in d.items() if isinstance(v, float)))
    if ex:
        print(f"extraction (worker thread): p50 {np.median(ex):.2f} ms, p99 {np.percentile(ex, 99):.2f} ms")
    if lockstep and run_sim > 0:
        # in lockstep the two processes' work per sim second is what the cores must do: a bound on the RTF
        ncpu = os.cpu_count() or 1
        per_s = {"app": 1e3 * app_cpu / run_sim, "sim": 1e3 * sim_cpu / run_sim}
        ceiling = ncpu * 1e3 / (per_s["app"] + per_s["sim"])
        figures.update(app_cpu_ms_per_sim_s=per_s["app"], sim_cpu_ms_per_sim_s=per_s["sim"], rtf_cpu_bound=ceiling)
        print(f"CPU per sim second of the flight: app {per_s['app']:.0f} ms (all threads), sim {per_s['sim']:.0f} ms: "
              f"on {ncpu} cores the RTF cannot exceed {ceiling:.1f} ({'pinned apart' if pinned else 'CPUs shared'})")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cpus")

    if chain is not None:
        figures.update(chain.report())
    if timers is not None and summary.control_steps:
        n = summary.control_steps
        print(f"\n=== app event-loop thread per control step ({n} steps): {cpu / n * 1e3:.3f} ms CPU ===")
        for label, total in timers.total.items():
            print(f"  {label:44s} {total / n * 1e3:7.3f} ms  ({timers.calls[label] / n:.2f} calls/step)")
            figures[f"timer_{label}_ms_per_step"] = total / n * 1e3
        own = cpu - sum(v for k, v in timers.total.items() if "not the app's" in k)
        rest = cpu - sum(timers.total.values())
        print(f"  {'event loop and the rest (CPU - timed)':44s} {rest / n * 1e3:7.3f} ms")
        print(f"  {'app own work (CPU - EKF)':44s} {own / n * 1e3:7.3f} ms")
        figures["app_own_ms_per_step"] = own / n * 1e3
    if prof is not None:
        st = pstats.Stats(prof)
        print(f"\n=== app (this process, event loop thread): {st.total_tt:.2f} s profiled ===")
        for label, (calls, cum) in _cum(st, APP_NEEDLES).items():
            print(f"  {label:32s} {cum:7.2f} s  ({calls} calls)")
        print(_top(st, args.top, "app", args.sort))
    if sim.profile_path is not None:
        if sim.profile_path.exists():
            ss = pstats.Stats(str(sim.profile_path))
            print(f"\n=== sim (child process): {ss.total_tt:.2f} s profiled (includes start-up) ===")
            for label, (calls, cum) in _cum(ss, SIM_NEEDLES).items():
                per = f", {cum / calls * 1e3:.3f} ms/call" if calls else ""
                print(f"  {label:32s} {cum:7.2f} s  ({calls} calls{per})")
                figures[f"sim_{label.strip()}_s"] = cum
            print(_top(ss, args.top, "sim", args.sort))
        else:
            print("(no sim profile written)")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2, default=float) + "\n")
    return 0 if summary.ok else 1


if __name__ == "__main__":
    sys.exit(main())

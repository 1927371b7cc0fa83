"""Figures of merit of a flight record: convergence, steady-state offsets, RMS tracking errors, setpoint rate,
link quality and failsafe events, as a dict (JSON) and as text.

Everything comes from the records themselves (``offboard.records.reader.load_run``): the vehicle's own telemetry in
the tlog (LOCAL_POSITION_NED, ATTITUDE_QUATERNION, HEARTBEAT), the setpoints sent, the features of each
frame, ``control.csv`` (phase of each step) and ``events.jsonl``. The task's goal (the goal line, the desired
speed and the goal image ``q*``) comes from the scenario tables of ``config.json``; without them the
task figures are left out and the link and event figures remain.

Definitions (time is the vehicle's clock, from the message stamps):

- servo window: first to last control step in the ``servo`` phase;
- ``|delta1| = |R^T q* - sum h_i|`` for each frame with features, with ``R`` the newest attitude telemetry
  at the frame time and ``q*`` the final (not ramped) goal image; the convergence time is the time from
  servo start after which ``|delta1|`` stays below ``fraction`` (1 % as in ``summarize``, and 10 %) of its
  value at servo start;
- position errors against the goal line ``xi* + s u``: lateral ``(xi - xi*) . (e3 x u)`` and height
  ``z - z*``; forward speed ``v . u`` against ``v_d``; the convergence time of the position is the time
  after which both stay within ``position_tolerance`` (0.1 m);
- steady state: the last third of the servo window (means = offsets; RMS = tracking errors), with the largest tilt
  (body z from the world down) and the roll rate's statistics from ATTITUDE_QUATERNION;
- setpoint rate: setpoints on the wire per second of wall time while streaming, and the gaps between them;
- latency: wall time from the first telemetry packet carrying a vehicle time ``t`` to the setpoint stamped
  ``t`` (the app's own state-to-setpoint delay, as seen at its link edge).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from offboard.analysis.json_safe import json_safe
from offboard.analysis.packets import SETPOINT_TYPES, sender, setpoint_stamp, setpoint_values, vehicle_ids
from offboard.analysis.rebuild import scenario_from_config
from offboard.analysis.recorded_config import merge_overrides
from offboard.app.telemetry import GCS_OR_COMPANION_TYPES
from offboard.core.autopilots import PX4, autopilot_for
from offboard.core.features import LineFeatures
from offboard.core.geometry import quat_to_rot, rot_to_euler
from offboard.records.reader import RunData
from offboard.records.stamps import ms_to_s
from offboard.records.tlog import sequence_gaps
from offboard.records.writer import LINK_IN, LINK_OUT

FAILSAFE_KINDS = ("failsafe", "refused", "warning", "aborted")


@dataclass
class FlightSeries:
    """Time series of one flight, vehicle time (s) unless said otherwise. Arrays may be empty."""

    t_pos: np.ndarray  # LOCAL_POSITION_NED stamps
    position: np.ndarray  # (n, 3) NED
    velocity: np.ndarray  # (n, 3) NED
    t_att: np.ndarray  # ATTITUDE_QUATERNION stamps
    euler: np.ndarray  # (n, 3) roll, pitch, yaw, rad
    quat: np.ndarray  # (n, 4)
    omega: np.ndarray  # (n, 3) body rates (rollspeed, pitchspeed, yawspeed), rad/s, at t_att
    t_feat: np.ndarray  # frame stamps of usable features
    delta1: np.ndarray  # |delta1| at those frames (nan without a goal)
    lines: np.ndarray  # line count per frame (all frames)
    t_frames: np.ndarray
    t_sp: np.ndarray  # setpoint stamps
    t_sp_wall: np.ndarray  # setpoint wall times
    sp: np.ndarray  # (n, 4) setpoint values
    phases: list[tuple[float, str]]  # (vehicle time, phase) at each change of control.csv's phase
    servo: tuple[float, float] | None  # servo window
    wall_to_vehicle: tuple[np.ndarray, np.ndarray]  # (wall, vehicle) pairs, for events
    modes: list[tuple[float, str, bool]]  # (wall, mode name, armed) at each change of the vehicle's mode
    goal: dict[str, Any] | None = None  # goal_position, across, direction, v_d, q_star
    control: dict[str, np.ndarray] = field(default_factory=dict)  # control.csv numeric columns

    def vehicle_time(self, t_wall: float | np.ndarray) -> Any:
        w, v = self.wall_to_vehicle
        if len(w) == 0:
            return np.nan if np.isscalar(t_wall) else np.full(np.shape(t_wall), np.nan)
        return np.interp(t_wall, w, v)


def flight_series(
    run: RunData, overrides: Sequence[Mapping[str, Any]] | None = None, base: Mapping[str, Any] | None = None
) -> FlightSeries:
    """The series of ``run``; ``base`` (a scenario) is merged under the recorded config, ``overrides`` over it."""
    veh = vehicle_ids(run.records)
    pos_t, pos, vel = [], [], []
    att_t, quat, rates = [], [], []
    sp_t, sp_w, sp = [], [], []
    pairs_w, pairs_v = [], []
    modes: list[tuple[float, str, bool]] = []
    last_mode = None
    for r in run.records:
        m = r.msg
        from_vehicle = (r.link == LINK_IN or not run.run_folder) and (veh is None or sender(r) == veh)
        typ = r.type
        if from_vehicle:
            if typ == "LOCAL_POSITION_NED":
                pos_t.append(ms_to_s(m.time_boot_ms))
                pos.append((m.x, m.y, m.z))
                vel.append((m.vx, m.vy, m.vz))
            elif typ == "ATTITUDE_QUATERNION":
                q = (m.q1, m.q2, m.q3, m.q4)
                if all(map(math.isfinite, q)) and 0.5 < math.sqrt(sum(x * x for x in q)) < 1.5:
                    att_t.append(ms_to_s(m.time_boot_ms))
                    quat.append(q)
                    rates.append((m.rollspeed, m.pitchspeed, m.yawspeed))
                    pairs_w.append(r.t)
                    pairs_v.append(ms_to_s(m.time_boot_ms))
            elif typ == "HEARTBEAT" and m.type not in GCS_OR_COMPANION_TYPES:
                mode = ((autopilot_for(m.autopilot) or PX4).mode_name(m.custom_mode), bool(m.base_mode & 128))
                if mode != last_mode:
                    modes.append((r.t, *mode))
                    last_mode = mode
        elif typ in SETPOINT_TYPES and (r.link == LINK_OUT or not run.run_folder):
            sp_t.append(setpoint_stamp(m))
            sp_w.append(r.t)
            sp.append(setpoint_values(m))
    att_t_a = np.asarray(att_t)
    quat_a = np.asarray(quat, dtype=float).reshape(-1, 4)
    euler = np.array([rot_to_euler(quat_to_rot(q)) for q in quat_a]).reshape(-1, 3)
    # phases from control.csv
    phases: list[tuple[float, str]] = []
    ctl_cols: dict[str, list[float]] = {"t": [], "thrust": [], "sp_3": []}
    servo_t = []
    for row in run.control:
        try:
            t = float(row["t"])
        except (KeyError, ValueError):
            continue
        ph = row.get("phase", "")
        if not phases or phases[-1][1] != ph:
            phases.append((t, ph))
        if ph == "servo":
            servo_t.append(t)
        for k in ctl_cols:
            try:
                ctl_cols[k].append(float(row[k]))
            except (KeyError, ValueError):
                ctl_cols[k].append(math.nan)
    cfg = merge_overrides(run.config, overrides or [], base)
    sc = scenario_from_config(cfg)
    goal = None
    if sc is not None:
        target = sc.control_target()
        goal = {
            "goal_position": sc.goal_position,
            "across": sc.target.across,
            "direction": sc.target.direction,
            "v_d": float(sc.setpoint.speed),
            "q_star": np.asarray(target.q_star_world, dtype=float),
            "height": float(sc.setpoint.height),
        }
    t_feat, d1, t_frames, lines = [], [], [], []
    for f in run.features:
        feats = f.features
        t_frames.append(feats.t)
        lines.append(feats.count if isinstance(feats, LineFeatures) else 0)
        if not isinstance(feats, LineFeatures):
            continue
        t_feat.append(feats.t)
        if goal is None or len(att_t_a) == 0:
            d1.append(math.nan)
            continue
        i_att = int(np.searchsorted(att_t_a, feats.t, side="right")) - 1
        rot = quat_to_rot(quat_a[max(i_att, 0)])
        d1.append(float(np.linalg.norm(rot.T @ goal["q_star"] - feats.h.sum(axis=0))))
    order = np.argsort(pairs_w, kind="stable") if pairs_w else np.zeros(0, int)
    return FlightSeries(
        t_pos=np.asarray(pos_t),
        position=np.asarray(pos, dtype=float).reshape(-1, 3),
        velocity=np.asarray(vel, dtype=float).reshape(-1, 3),
        t_att=att_t_a,
        euler=euler,
        quat=quat_a,
        omega=np.asarray(rates, dtype=float).reshape(-1, 3),
        t_feat=np.asarray(t_feat),
        delta1=np.asarray(d1),
        lines=np.asarray(lines),
        t_frames=np.asarray(t_frames),
        t_sp=np.asarray(sp_t),
        t_sp_wall=np.asarray(sp_w),
        sp=np.asarray(sp, dtype=float).reshape(-1, 4),
        phases=phases,
        servo=(servo_t[0], servo_t[-1]) if servo_t else None,
        wall_to_vehicle=(np.asarray(pairs_w)[order], np.asarray(pairs_v)[order]),
        modes=modes,
        goal=goal,
        control={k: np.asarray(v) for k, v in ctl_cols.items()},
    )


def tilt_angles(quat: np.ndarray) -> np.ndarray:
    """The angle between the body z axis and the world down of each attitude ``(w, x, y, z)``, rad:
    ``acos(R_33) = acos(1 - 2 (x^2 + y^2))`` for a unit quaternion (normalised here)."""
    q = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return np.arccos(np.clip(1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1.0, 1.0))


def tracking_errors(s: FlightSeries) -> dict[str, np.ndarray]:
    """Lateral and height errors and forward speed at the LOCAL_POSITION_NED stamps (needs the goal)."""
    if s.goal is None or len(s.t_pos) == 0:
        return {}
    g = s.goal
    rel = s.position - g["goal_position"]
    return {
        "t": s.t_pos,
        "lateral": rel @ g["across"],
        "height": rel[:, 2],
        "v_forward": s.velocity @ g["direction"],
        "speed_error": s.velocity @ g["direction"] - g["v_d"],
    }


def _settle_time(t: np.ndarray, ok: np.ndarray, t0: float) -> float | None:
    """Time from ``t0`` after which ``ok`` holds to the end (None if it never settles)."""
    if len(t) == 0:
        return None
    bad = np.nonzero(~ok)[0]
    if bad.size == 0:
        return max(float(t[0]) - t0, 0.0)
    if bad[-1] + 1 >= len(t):
        return None
    return float(t[bad[-1] + 1]) - t0


def _stats(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {}
    return {"mean": float(np.mean(x)), "rms": float(np.sqrt(np.mean(x**2))), "max_abs": float(np.max(np.abs(x)))}


def _percentiles_ms(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {}
    return {
        "n": int(x.size),
        "p50_ms": float(np.percentile(x, 50) * 1e3),
        "p99_ms": float(np.percentile(x, 99) * 1e3),
        "max_ms": float(np.max(x) * 1e3),
    }


def link_statistics(run: RunData, s: FlightSeries | None = None) -> dict[str, Any]:
    """Message counts and rates by type, MAVLink sequence losses per sender, tlog damage, latency."""
    recs = run.records
    out: dict[str, Any] = {"tlog": {"records": run.tlog_stats.records, "bytes": run.tlog_stats.size,
                                    "bad_spans": len(run.tlog_stats.bad_spans),
                                    "bad_bytes": run.tlog_stats.bad_bytes}}  # fmt: skip
    if not recs:
        return out
    span = max(recs[-1].t - recs[0].t, 1e-9)
    out["duration_wall_s"] = recs[-1].t - recs[0].t
    for name, link in (("in", LINK_IN), ("out", LINK_OUT)):
        sel = [r for r in recs if r.link == link] if run.run_folder else (recs if name == "in" else [])
        counts = Counter(r.type for r in sel)
        out[name] = {
            "packets": len(sel),
            "by_type": {k: {"count": v, "rate_hz": v / span} for k, v in counts.most_common()},
        }
    gaps = sequence_gaps(recs, LINK_IN if run.run_folder else None)
    out["sequence"] = {f"{k[0]}/{k[1]}": v for k, v in gaps.items()}
    out["rx_lost"] = sum(v["lost"] for v in gaps.values())
    out["rx_loss_fraction"] = out["rx_lost"] / max(sum(v["packets"] + v["lost"] for v in gaps.values()), 1)
    if s is not None:
        lat = setpoint_latency(run, s)
        out["latency_state_to_setpoint"] = _percentiles_ms(lat[1])
    return out


def setpoint_latency(run: RunData, s: FlightSeries) -> tuple[np.ndarray, np.ndarray]:
    """(setpoint wall times, latency s): from the first telemetry packet of vehicle time t to the setpoint
    stamped t. Setpoints whose stamp no telemetry carried (hold setpoints before any) are left out."""
    first: dict[int, float] = {}
    veh = vehicle_ids(run.records)
    for r in run.records:
        if r.link != LINK_IN and run.run_folder:
            continue
        m = r.msg
        if veh is not None and sender(r) != veh:
            continue
        if r.type in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"):
            key = int(m.time_boot_ms)
        elif r.type in ("HIGHRES_IMU", "ODOMETRY"):
            key = int(round(m.time_usec * 1e-3))
        else:
            continue
        first.setdefault(key, r.t)
    tw, lat = [], []
    for t, w in zip(s.t_sp, s.t_sp_wall):
        k = int(round(t * 1e3))
        if k in first and w >= first[k]:
            tw.append(w)
            lat.append(w - first[k])
    return np.asarray(tw), np.asarray(lat)


def flight_report(
    run: RunData,
    *,
    fractions: tuple[float, ...] = (0.01, 0.1),
    position_tolerance: float = 0.1,
    overrides: Sequence[Mapping[str, Any]] | None = None,
    base: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    s = flight_series(run, overrides, base)
    rep: dict[str, Any] = {"run": str(run.path), "warnings": list(run.warnings)}
    if run.summary:
        rep["outcome"] = {k: run.summary.get(k) for k in ("outcome", "reason", "final_phase", "servo_time")}
    # phases
    rep["phases"] = [{"t": t, "phase": ph} for t, ph in s.phases]
    if s.servo is not None:
        t0, t1 = s.servo
        rep["servo_window_s"] = [t0, t1]
        rep["servo_duration_s"] = t1 - t0
        servo: dict[str, Any] = {}
        sel = (s.t_feat >= t0) & (s.t_feat <= t1) & np.isfinite(s.delta1)
        if sel.any():
            tf, d1 = s.t_feat[sel], s.delta1[sel]
            servo["delta1_initial"] = float(d1[0])
            servo["delta1_final"] = float(d1[-1])
            servo["convergence_time_s"] = {f"{100 * f:g}%": _settle_time(tf, d1 <= f * d1[0], t0) for f in fractions}
        err = tracking_errors(s)
        if err:
            te = err["t"]
            inside = (te >= t0) & (te <= t1)
            ok = (np.abs(err["lateral"]) <= position_tolerance) & (np.abs(err["height"]) <= position_tolerance)
            servo["position_convergence_time_s"] = _settle_time(te[inside], ok[inside], t0)
            servo["position_tolerance_m"] = position_tolerance
            t_ss = t0 + (t1 - t0) * 2.0 / 3.0
            ss = (te >= t_ss) & (te <= t1)
            steady: dict[str, Any] = {"window_s": [t_ss, t1], "samples": int(ss.sum())}
            for name in ("lateral", "height", "speed_error"):
                steady[name] = _stats(err[name][ss])
            steady["v_forward_mean"] = float(np.mean(err["v_forward"][ss])) if ss.any() else None
            steady["v_d"] = s.goal["v_d"] if s.goal else None
            att = (s.t_att >= t_ss) & (s.t_att <= t1)
            if att.any():
                steady["roll_mean_deg"] = float(np.degrees(np.mean(s.euler[att, 0])))
                steady["pitch_mean_deg"] = float(np.degrees(np.mean(s.euler[att, 1])))
                steady["tilt_max_deg"] = float(np.degrees(np.max(tilt_angles(s.quat[att]))))
                steady["roll_rate"] = _stats(s.omega[att, 0])
            fsel = (s.t_feat >= t_ss) & (s.t_feat <= t1) & np.isfinite(s.delta1)
            steady["delta1"] = _stats(s.delta1[fsel])
            servo["steady_state"] = steady
            servo["rms_tracking_servo"] = {
                n: _stats(err[n][inside]).get("rms") for n in ("lateral", "height", "speed_error")
            }
        rep["servo"] = servo
    # setpoints
    if len(s.t_sp_wall) > 1:
        dt = np.diff(s.t_sp_wall)
        span = s.t_sp_wall[-1] - s.t_sp_wall[0]
        sp: dict[str, Any] = {
            "count": int(len(s.t_sp_wall)),
            "rate_hz": (len(s.t_sp_wall) - 1) / span if span > 0 else None,
            "rate_vehicle_hz": (len(s.t_sp) - 1) / (s.t_sp[-1] - s.t_sp[0]) if s.t_sp[-1] > s.t_sp[0] else None,
            "interval": _percentiles_ms(dt),
            "gaps_over_50ms": int(np.sum(dt > 0.05)),
        }
        if s.servo is not None:
            t0, t1 = s.servo
            inside = (s.t_sp >= t0) & (s.t_sp <= t1)
            w = s.t_sp_wall[inside]
            if len(w) > 1 and w[-1] > w[0]:
                sp["servo_rate_hz"] = (len(w) - 1) / (w[-1] - w[0])
        rep["setpoints"] = sp
    # frames
    if len(s.t_frames):
        rep["frames"] = {
            "count": int(len(s.t_frames)),
            "lost": int(np.sum(s.lines == 0)),
            "rate_hz": (len(s.t_frames) - 1) / (s.t_frames[-1] - s.t_frames[0]) if len(s.t_frames) > 1 and
            s.t_frames[-1] > s.t_frames[0] else None,
        }  # fmt: skip
    rep["link"] = link_statistics(run, s)
    # events
    events = []
    for e in run.events:
        kind = e.get("event", "")
        if kind in FAILSAFE_KINDS or (kind == "statustext" and int(e.get("severity", 7)) <= 4):
            tw = e.get("t_wall")
            events.append({
                "event": kind,
                "text": e.get("text", ""),
                "t_wall": tw,
                "t": float(s.vehicle_time(float(tw))) if tw is not None else None,
            })  # fmt: skip
    rep["failsafe_events"] = events
    rep["transitions"] = [
        {"src": e.get("src"), "dst": e.get("dst"), "text": e.get("text", ""),
         "t": float(s.vehicle_time(float(e["t_wall"]))) if "t_wall" in e else None}
        for e in run.events if e.get("event") == "transition"
    ]  # fmt: skip
    return json_safe(rep)


def _fmt(x: Any, spec: str = ".3f", unit: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:{spec}}{unit}"


def format_report(rep: Mapping[str, Any]) -> str:
    out = [f"flight record {rep['run']}"]
    oc = rep.get("outcome")
    if oc:
        out.append(f"  outcome: {oc.get('outcome')} ({oc.get('reason')}), final phase {oc.get('final_phase')}")
    if "servo_window_s" in rep:
        t0, t1 = rep["servo_window_s"]
        out.append(f"  servo: t = {t0:.2f} .. {t1:.2f} s ({t1 - t0:.2f} s of vehicle time)")
        sv = rep.get("servo", {})
        if "delta1_initial" in sv:
            conv = ", ".join(f"{k}: {_fmt(v, '.2f', ' s')}" for k, v in sv["convergence_time_s"].items())
            out.append(f"  |delta1|: {sv['delta1_initial']:.4f} -> {sv['delta1_final']:.4f}; convergence ({conv})")
        if "position_convergence_time_s" in sv:
            out.append(f"  position within {sv['position_tolerance_m']} m of the goal line after "
                       f"{_fmt(sv['position_convergence_time_s'], '.2f', ' s')}")  # fmt: skip
        ss = sv.get("steady_state")
        if ss:
            lat, hei, spd = ss["lateral"], ss["height"], ss["speed_error"]
            out.append(f"  steady state ({ss['window_s'][0]:.2f} .. {ss['window_s'][1]:.2f} s): lateral offset "
                       f"{_fmt(lat.get('mean'), '+.4f', ' m')} (RMS {_fmt(lat.get('rms'), '.4f')}), height error "
                       f"{_fmt(hei.get('mean'), '+.4f', ' m')} (RMS {_fmt(hei.get('rms'), '.4f')}), v_forward "
                       f"{_fmt(ss.get('v_forward_mean'), '.3f')} m/s for v_d = {_fmt(ss.get('v_d'), '.3f')} "
                       f"(RMS speed error {_fmt(spd.get('rms'), '.4f')})")  # fmt: skip
            if "pitch_mean_deg" in ss:
                out.append(f"    roll {ss['roll_mean_deg']:+.3f} deg, pitch {ss['pitch_mean_deg']:+.3f} deg, "
                           f"tilt max {ss['tilt_max_deg']:.2f} deg, roll rate RMS "
                           f"{_fmt(ss['roll_rate'].get('rms'), '.4f', ' rad/s')}, "
                           f"|delta1| RMS {_fmt(ss['delta1'].get('rms'), '.4f')}")  # fmt: skip
    sp = rep.get("setpoints")
    if sp:
        iv = sp["interval"]
        out.append(f"  setpoints: {sp['count']} at {_fmt(sp['rate_hz'], '.1f')} Hz of wall time, "
                   f"{_fmt(sp.get('rate_vehicle_hz'), '.1f')} Hz of vehicle time "
                   f"(servo {_fmt(sp.get('servo_rate_hz'), '.1f')} Hz); interval p50 {iv['p50_ms']:.2f} ms, "
                   f"p99 {iv['p99_ms']:.2f} ms, max {iv['max_ms']:.1f} ms; "
                   f"{sp['gaps_over_50ms']} gaps > 50 ms")  # fmt: skip
    fr = rep.get("frames")
    if fr:
        out.append(f"  frames: {fr['count']} at {_fmt(fr['rate_hz'], '.1f')} Hz, {fr['lost']} without lines")
    ln = rep.get("link", {})
    if "in" in ln:
        lat = ln.get("latency_state_to_setpoint") or {}
        out.append(f"  link: {ln['in']['packets']} in, {ln['out']['packets']} out over {ln['duration_wall_s']:.1f} s; "
                   f"{ln['rx_lost']} lost by sequence ({100 * ln['rx_loss_fraction']:.2f} %); tlog "
                   f"{ln['tlog']['bad_spans']} bad span(s), {ln['tlog']['bad_bytes']} B")  # fmt: skip
        if lat:
            out.append(f"  latency telemetry -> setpoint: p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms, "
                       f"max {lat['max_ms']:.2f} ms")  # fmt: skip
    ev = rep.get("failsafe_events", [])
    out.append(f"  failsafe/refusal/warning events: {len(ev)}")
    for e in ev[:20]:
        out.append(f"    t = {_fmt(e['t'], '.2f', ' s')}: {e['event']}: {e['text']}")
    for w in rep.get("warnings", []):
        out.append(f"  warning: {w}")
    return "\n".join(out)


__all__ = ["FlightSeries", "flight_report", "flight_series", "format_report", "link_statistics", "tracking_errors"]

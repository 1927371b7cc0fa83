"""PNG figures of a flight record (``offboard plot RUN``).

- ``flight.png``: the paper's layout (Fig. 7, and Fig. 9/10's steady-state row), drawn by
  ``offboard.analysis.plots.trajectory_figure`` from the servo window of the record: position, attitude and velocity
  from the vehicle's telemetry, ``|delta1|`` from the recorded features (against the final goal ``q*``) and
  the Lyapunov function ``L`` the controller computed (from a replay of the record);
- ``errors.png``: the whole flight: lateral / height error to the goal line, forward speed error, ``|delta1|``
  and the line count per frame, with the mission phases shaded;
- ``link.png``: message rates by type (received) and the setpoint rate (sent), packets lost by MAVLink
  sequence number per sender, telemetry -> setpoint latency, and a time line of the mission phases, the
  vehicle's mode and arming, and failsafe / refusal events.

Files at the edge only: each function writes one PNG; the data come from ``offboard.analysis.report``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from offboard.analysis.plots import trajectory_figure
from offboard.analysis.report import FAILSAFE_KINDS, FlightSeries, flight_series, setpoint_latency, tracking_errors
from offboard.records.reader import RunData
from offboard.records.writer import LINK_IN, LINK_OUT

PHASE_COLORS = {"idle": "#dddddd", "takeoff": "#cfe2f3", "servo": "#d9ead3", "hover": "#fce5cd"}


def _hold(t_src: np.ndarray, x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Zero-order hold of ``x(t_src)`` at ``t`` (nan before the first sample)."""
    if len(t_src) == 0:
        return np.full(len(t), np.nan)
    k = np.searchsorted(t_src, t, side="right") - 1
    out = x[np.clip(k, 0, len(x) - 1)].astype(float)
    out[k < 0] = np.nan
    return out


def paper_columns(s: FlightSeries, lyapunov: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """The columns ``trajectory_figure`` draws, on the LOCAL_POSITION_NED stamps of the servo window (the
    whole record without one), time from the window's start."""
    t = s.t_pos
    if s.servo is not None:
        sel = (t >= s.servo[0]) & (t <= s.servo[1])
        t0 = s.servo[0]
    else:
        sel = np.ones(len(t), bool)
        t0 = float(t[0]) if len(t) else 0.0
    tt = t[sel]
    cols: dict[str, np.ndarray] = {"t": tt - t0}
    for i, name in enumerate("xyz"):
        cols[name] = s.position[sel, i]
        cols["v" + name] = s.velocity[sel, i]
    eul = s.euler.copy()
    if len(eul):
        eul[:, 2] = np.unwrap(eul[:, 2])
    for i, name in enumerate(("roll", "pitch", "yaw")):
        cols[name] = np.interp(tt, s.t_att, eul[:, i]) if len(s.t_att) else np.full(len(tt), np.nan)
    cols["delta1_norm"] = _hold(s.t_feat, s.delta1, tt)
    if lyapunov is not None and len(lyapunov[0]):
        cols["lyapunov"] = _hold(lyapunov[0], lyapunov[1], tt)
    else:
        cols["lyapunov"] = np.full(len(tt), np.nan)
    err = tracking_errors(s)
    cols["v_forward"] = err["v_forward"][sel] if err else cols["vx"]
    return cols


Series = tuple[np.ndarray, np.ndarray]  # (vehicle time, value)


def _lyapunov_from_replay(run: RunData, base: Mapping[str, Any] | None = None) -> Series | None:
    if not run.run_folder:
        return None
    from offboard.analysis.replay import replay

    try:
        res = replay(run, base=base)
    except Exception:  # a config the replay cannot rebuild: the figure goes without L
        return None
    pts = [(st.stamp, st.lyapunov) for st in res.steps if st.phase == "servo" and np.isfinite(st.lyapunov)]
    if not pts:
        return None
    a = np.array(pts)
    return a[:, 0], a[:, 1]


def flight_figure(
    run: RunData, s: FlightSeries, path: Path, lyapunov: Series | None = None, base: Mapping[str, Any] | None = None
) -> Path:
    cols = paper_columns(s, lyapunov if lyapunov is not None else _lyapunov_from_replay(run, base))
    setpoint = {"speed": s.goal["v_d"]} if s.goal is not None else None
    window = "servo window" if s.servo is not None else "whole record"
    trajectory_figure(cols, f"{run.path.name}: {window}, t from {cols['t'][0] if len(cols['t']) else 0:.0f}", path,
                      setpoint)  # fmt: skip
    return path


def _same_time(t: float) -> float:
    return t


def _shade_phases(
    ax: Any, phases: list[tuple[float, str]], t_end: float, to_axis: Callable[[float], float] = _same_time
) -> None:
    for i, (t, ph) in enumerate(phases):
        t1 = phases[i + 1][0] if i + 1 < len(phases) else t_end
        ax.axvspan(to_axis(t), to_axis(t1), color=PHASE_COLORS.get(ph, "#eeeeee"), alpha=0.5, lw=0)


def errors_figure(run: RunData, s: FlightSeries, path: Path) -> Path:
    fig, ax = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    t_end = float(s.t_sp[-1]) if len(s.t_sp) else (float(s.t_pos[-1]) if len(s.t_pos) else 0.0)
    for a in ax:
        _shade_phases(a, s.phases, t_end)
    err = tracking_errors(s)
    if err and s.goal is not None:
        ax[0].plot(err["t"], err["lateral"], label="lateral (across the lines)")
        ax[0].plot(err["t"], err["height"], label="height (z - z*)")
        ax[1].plot(err["t"], err["v_forward"], label="v . u")
        ax[1].axhline(s.goal["v_d"], color="k", ls="--", lw=0.8, label="v_d")
    else:
        for i, name in enumerate("xyz"):
            ax[0].plot(s.t_pos, s.position[:, i], label=name)
            ax[1].plot(s.t_pos, s.velocity[:, i], label="v" + name)
    ax[0].set_ylabel("m")
    ax[0].set_title("position error to the goal line" if err else "position (NED)")
    ax[1].set_ylabel("m/s")
    ax[1].set_title("forward speed" if err else "velocity (NED)")
    ok = np.isfinite(s.delta1) & (s.delta1 > 0)
    if ok.any():
        ax[2].semilogy(s.t_feat[ok], s.delta1[ok], ".", ms=3, label="|delta1| (final goal)")
    ax[2].set_title("image error")
    if len(s.t_frames):
        ax[3].step(s.t_frames, s.lines, where="post", label="lines per frame")
    if len(s.t_sp):
        ax[3].plot(s.t_sp, s.sp[:, 3], lw=0.8, label="throttle / thrust setpoint")
    ax[3].set_title("features and thrust setpoint")
    ax[3].set_xlabel("vehicle time [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=8, loc="upper right")
    fig.suptitle(f"{run.path.name}: tracking (phases shaded: " + ", ".join(PHASE_COLORS) + ")")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def link_figure(run: RunData, s: FlightSeries, path: Path, top: int = 7) -> Path:
    recs = run.records
    fig, ax = plt.subplots(4, 1, figsize=(11, 11), sharex=True)
    if not recs:
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return path
    w0 = recs[0].t
    span = max(recs[-1].t - w0, 1e-6)
    bins = np.arange(0.0, span + 1.0, 1.0)
    incoming = [r for r in recs if r.link == LINK_IN] if run.run_folder else recs
    counts = Counter(r.type for r in incoming)
    for name, _ in counts.most_common(top):
        t = np.array([r.t - w0 for r in incoming if r.type == name])
        h, _ = np.histogram(t, bins)
        ax[0].step(bins[:-1], h, where="post", label=f"in {name}")
    if len(s.t_sp_wall):
        h, _ = np.histogram(s.t_sp_wall - w0, bins)
        ax[0].step(bins[:-1], h, where="post", color="k", lw=1.5, label="out setpoints")
    ax[0].set_ylabel("messages / s")
    ax[0].set_title("message rates (1 s bins)")
    # sequence losses
    last: dict[tuple[int, int], int] = {}
    lost: dict[tuple[int, int], list[tuple[float, int]]] = {}
    for r in incoming:
        key = (r.msg.get_srcSystem(), r.msg.get_srcComponent())
        seq = r.msg.get_seq()
        if key in last:
            gap = (seq - last[key] - 1) % 256
            if gap < 128:
                lst = lost.setdefault(key, [(0.0, 0)])
                if gap:
                    lst.append((r.t - w0, lst[-1][1] + gap))
        last[key] = seq
    for key, lst in lost.items():
        lst.append((span, lst[-1][1]))
        a = np.array(lst)
        ax[1].step(a[:, 0], a[:, 1], where="post", label=f"from {key[0]}/{key[1]}")
    offsets = np.array([r.offset for r in recs])
    for b in run.tlog_stats.bad_spans:  # at the time of the record before the damage
        k = max(int(np.searchsorted(offsets, b.start)) - 1, 0)
        ax[1].axvline(recs[k].t - w0, color="r", lw=0.8, ls=":")
    ax[1].set_ylabel("packets")
    ax[1].set_title(f"packets lost (MAVLink sequence gaps); tlog bad spans: {len(run.tlog_stats.bad_spans)}")
    tw, lat = setpoint_latency(run, s)
    if len(tw):
        ax[2].plot(tw - w0, lat * 1e3, ".", ms=2)
        ax[2].set_ylim(0.0, float(np.percentile(lat, 99.5)) * 1.3e3 + 0.1)
    ax[2].set_ylabel("ms")
    ax[2].set_title("latency: first telemetry of vehicle time t -> setpoint stamped t")
    # time line: phases (from control.csv, vehicle time -> wall), vehicle mode, events
    wv, vv = s.wall_to_vehicle

    def v2w(t: float) -> float:
        return float(np.interp(t, vv, wv)) - w0 if len(vv) else t

    _shade_phases(ax[3], s.phases, float(s.t_sp[-1]) if len(s.t_sp) else 0.0, v2w)
    for t_phase, ph in s.phases:
        ax[3].text(v2w(t_phase), 2.6, ph, fontsize=7, rotation=90, va="top")
    if s.modes:
        mt = [m[0] - w0 for m in s.modes] + [span]
        labels = [m[1] for m in s.modes]
        names = sorted(set(labels))
        y = [names.index(x) / max(len(names), 1) for x in labels]
        ax[3].step(mt, [*y, y[-1]], where="post", color="b", label="vehicle mode")
        shown = None
        for t_mode, lab, yy in zip(mt, labels, y):
            if lab != shown:
                ax[3].text(t_mode, yy + 0.03, lab, fontsize=7, color="b")
                shown = lab
        arm = [1.2 if m[2] else 1.05 for m in s.modes]
        ax[3].step(mt, [*arm, arm[-1]], where="post", color="g", label="armed (high)")
    for e in run.events:
        if e.get("event") in FAILSAFE_KINDS and "t_wall" in e:
            x = float(e["t_wall"]) - w0
            ax[3].axvline(x, color="r", lw=1.2)
            ax[3].text(x, 1.5, f"{e['event']}: {str(e.get('text', ''))[:40]}", fontsize=7, color="r", rotation=90,
                       va="bottom")  # fmt: skip
    ax[3].set_ylim(-0.1, 2.7)
    ax[3].set_yticks([])
    ax[3].set_title("mission phases (shaded), vehicle mode and arming, failsafe/refusal events (red)")
    ax[3].set_xlabel("wall time from the first record [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{run.path.name}: link and events ({len(recs)} records, "
                 f"{sum(1 for r in recs if r.link == LINK_OUT) if run.run_folder else 0} sent)")  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_run(
    run: RunData, out_dir: str | Path, lyapunov: Series | None = None, base: Mapping[str, Any] | None = None
) -> dict[str, Path]:
    """All figures of a record into ``out_dir`` (``base``: a scenario for records whose config lacks one)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = flight_series(run, None, base)
    paths = {"link": link_figure(run, s, out / "link.png"), "errors": errors_figure(run, s, out / "errors.png")}
    if len(s.t_pos):
        paths["flight"] = flight_figure(run, s, out / "flight.png", lyapunov, base)
    return paths


__all__ = ["errors_figure", "flight_figure", "link_figure", "paper_columns", "plot_run"]

"""What a replay found: each re-computed setpoint beside the recorded one (or, for a foreign tlog, the
estimator beside the autopilot's estimate), its summary, its files and its lines for the terminal."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.analysis.json_safe import json_safe
from offboard.analysis.packets import Setpoint
from offboard.records.tlog import TlogStats


@dataclass
class ReplayStep:
    """One recorded setpoint and its replay."""

    index: int
    t_wall: float
    stamp: float
    phase: str
    recorded: Setpoint
    replayed: Setpoint | None
    identical: bool
    status: str = ""
    delta1_norm: float = math.nan
    lyapunov: float = math.nan
    thrust_n: float = math.nan
    estimate: tuple[float, ...] = ()  # roll, pitch, yaw, vx, vy, vz (body), p, q, r
    error: str = ""


@dataclass
class EstimatorPoint:
    t: float
    estimate: tuple[float, ...]  # roll, pitch, yaw, vn, ve, vd
    reference: tuple[float, ...]  # the autopilot's: roll, pitch, yaw, vn, ve, vd (nan where missing)


@dataclass
class ReplayResult:
    steps: list[ReplayStep]
    estimator_points: list[EstimatorPoint]
    mode: str  # "control" (setpoints re-computed) or "estimator" (foreign tlog: the estimator alone)
    estimator: str
    hover_thrust: float | None
    overrides: list[Mapping[str, Any]]
    config: dict[str, Any]
    features_fed: int
    packets_fed: int
    warnings: list[str]
    tlog: TlogStats
    counters: dict[str, int] = field(default_factory=dict)

    def diff_summary(self) -> dict[str, Any]:
        steps = self.steps
        comparable = [s for s in steps if s.replayed is not None]
        out: dict[str, Any] = {
            "mode": self.mode,
            "estimator": self.estimator,
            "overrides": self.overrides,
            "hover_thrust": self.hover_thrust,
            "setpoints_recorded": len(steps),
            "setpoints_replayed": len(comparable),
            "identical": sum(s.identical for s in steps),
            "different": sum(1 for s in comparable if not s.identical),
            "not_replayed": len(steps) - len(comparable),
            "features_fed": self.features_fed,
            "packets_fed": self.packets_fed,
            "tlog": {
                "records": self.tlog.records,
                "bad_spans": [dataclasses.asdict(b) for b in self.tlog.bad_spans],
                "bad_bytes": self.tlog.bad_bytes,
            },
            "warnings": self.warnings,
            "counters": self.counters,
        }
        if comparable:
            out.update(_setpoint_differences(comparable))
        if self.estimator_points:
            out.update(_estimator_differences(self.estimator_points))
        return out


def _setpoint_differences(comparable: list[ReplayStep]) -> dict[str, Any]:
    rec = np.array([s.recorded for s in comparable])
    rep = np.array([s.replayed for s in comparable])
    d = rep - rec
    out: dict[str, Any] = {
        "max_abs_diff": np.abs(d).max(axis=0).tolist(),
        "rms_diff": np.sqrt(np.mean(d**2, axis=0)).tolist(),
    }
    by_phase: dict[str, dict[str, int]] = {}
    for s in comparable:
        b = by_phase.setdefault(s.phase, {"steps": 0, "identical": 0})
        b["steps"] += 1
        b["identical"] += int(s.identical)
    out["by_phase"] = by_phase
    first = next((s for s in comparable if not s.identical), None)
    if first is not None:
        out["first_difference"] = {
            "index": first.index,
            "stamp": first.stamp,
            "phase": first.phase,
            "recorded": list(first.recorded),
            "replayed": list(first.replayed or ()),
        }
    return out


def _estimator_differences(points: list[EstimatorPoint]) -> dict[str, Any]:
    est = np.array([p.estimate for p in points])
    ref = np.array([p.reference for p in points])
    d = est - ref
    d[:, :3] = (d[:, :3] + math.pi) % (2.0 * math.pi) - math.pi
    ok = np.all(np.isfinite(d), axis=1)
    if not ok.any():
        return {}
    dd = d[ok]
    return {
        "estimator_vs_autopilot": {
            "points": int(ok.sum()),
            "rms_attitude_deg": np.degrees(np.sqrt(np.mean(dd[:, :3] ** 2, axis=0))).tolist(),
            "rms_velocity_ned_m_s": np.sqrt(np.mean(dd[:, 3:] ** 2, axis=0)).tolist(),
            "max_attitude_deg": float(np.degrees(np.abs(dd[:, :3]).max())),
        }
    }


# -- files ---------------------------------------------------------------------------------------------------

REPLAY_COLUMNS = (
    "index", "t_wall", "t", "phase", "status",
    "rec_0", "rec_1", "rec_2", "rec_3", "rep_0", "rep_1", "rep_2", "rep_3",
    "diff_0", "diff_1", "diff_2", "diff_3", "identical",
    "delta1_norm", "lyapunov", "thrust_N",
    "est_roll", "est_pitch", "est_yaw", "est_vx", "est_vy", "est_vz", "est_p", "est_q", "est_r", "error",
)  # fmt: skip
ESTIMATOR_COLUMNS = (
    "t", "roll", "pitch", "yaw", "vn", "ve", "vd", "ap_roll", "ap_pitch", "ap_yaw", "ap_vn", "ap_ve", "ap_vd",
)  # fmt: skip


def _step_row(s: ReplayStep) -> tuple[object, ...]:
    rep = s.replayed if s.replayed is not None else (math.nan,) * 4
    est = s.estimate if s.estimate else (math.nan,) * 9
    return (
        s.index, f"{s.t_wall:.6f}", f"{s.stamp:.6f}", s.phase, s.status,
        *(repr(v) for v in s.recorded), *(repr(v) for v in rep),
        *(repr(a - b) for a, b in zip(rep, s.recorded)), int(s.identical),
        repr(s.delta1_norm), repr(s.lyapunov), repr(s.thrust_n), *(repr(v) for v in est), s.error,
    )  # fmt: skip


def write_replay(result: ReplayResult, out_dir: str | Path) -> dict[str, Path]:
    """``control_replayed.csv`` (recorded beside re-computed setpoints), ``estimator_replayed.csv`` (foreign
    tlogs) and ``diff.json`` in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    if result.mode == "control":
        p = out / "control_replayed.csv"
        with open(p, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(REPLAY_COLUMNS)
            w.writerows(_step_row(s) for s in result.steps)
        paths["control"] = p
    if result.estimator_points:
        p = out / "estimator_replayed.csv"
        with open(p, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(ESTIMATOR_COLUMNS)
            for pt in result.estimator_points:
                w.writerow((f"{pt.t:.6f}", *(repr(v) for v in pt.estimate), *(repr(v) for v in pt.reference)))
        paths["estimator"] = p
    p = out / "diff.json"
    p.write_text(json.dumps(json_safe(result.diff_summary()), indent=2) + "\n", encoding="utf-8")
    paths["diff"] = p
    return paths


def format_diff(summary: Mapping[str, Any]) -> str:
    """A few lines for the terminal."""
    lines = []
    if summary.get("mode") == "estimator":
        ev = summary.get("estimator_vs_autopilot")
        lines.append(f"estimator-only replay ({summary['estimator']}) on {summary['packets_fed']} packets")
        if ev:
            att = ", ".join(f"{v:.3f}" for v in ev["rms_attitude_deg"])
            vel = ", ".join(f"{v:.3f}" for v in ev["rms_velocity_ned_m_s"])
            lines.append(f"  vs the autopilot's estimate ({ev['points']} points): RMS attitude [{att}] deg "
                         f"(roll, pitch, yaw), RMS velocity [{vel}] m/s (N, E, D)")  # fmt: skip
    else:
        lines.append(
            f"replayed {summary['setpoints_replayed']} of {summary['setpoints_recorded']} setpoints "
            f"({summary['estimator']} estimator, {summary['features_fed']} feature results): "
            f"{summary['identical']} identical, {summary['different']} different"
        )
        if "max_abs_diff" in summary:
            lines.append(
                "  max |replayed - recorded| per channel: " + ", ".join(f"{v:.3g}" for v in summary["max_abs_diff"])
            )
        if "first_difference" in summary:
            fd = summary["first_difference"]
            lines.append(f"  first difference: setpoint #{fd['index']} at t = {fd['stamp']:.3f} s ({fd['phase']})")
        for ph, b in summary.get("by_phase", {}).items():
            lines.append(f"  {ph}: {b['identical']}/{b['steps']} identical")
    guessed = summary.get("counters", {}).get("hold_positions_guessed", 0)
    if guessed:
        lines.append(f"  note: {guessed} hold position(s) not in the records, taken from the telemetry position "
                     "when the hover phase began (exact for a vehicle at rest)")  # fmt: skip
    for w in summary.get("warnings", []):
        lines.append(f"  warning: {w}")
    return "\n".join(lines)


__all__ = ["EstimatorPoint", "ReplayResult", "ReplayStep", "format_diff", "write_replay"]

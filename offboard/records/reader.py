"""Flight records read back: a run folder written by :class:`offboard.records.writer.RunRecorder`, or a bare
``.tlog`` (QGroundControl, MAVProxy), loaded into one :class:`RunData`.

What the writer writes, the reader reads: ``flight.tlog`` (every packet in and out), ``frames.csv`` and
``features.jsonl`` (one row each per feature result), ``control.csv``, ``events.jsonl``, ``config.json`` and
``summary.json``. A file cut by a crash is read up to the damage; what had to be skipped is listed in
:attr:`RunData.warnings`.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.core.features import FeaturesLost, LineFeatures
from offboard.records.tlog import TlogRecord, TlogStats, read_tlog_file
from offboard.records.writer import TLOG_NAME

Progress = Callable[[float], None] | None


@dataclass
class FeatureRecord:
    """One feature result as recorded: its wall time of arrival, the features and the frame's sequence number."""

    t_wall: float
    features: LineFeatures | FeaturesLost
    seq: int | None = None


@dataclass
class RunData:
    """A run folder (or a bare tlog) loaded into memory."""

    path: Path
    tlog_path: Path
    records: list[TlogRecord]
    tlog_stats: TlogStats
    run_folder: bool  # an offboard run folder: direction in the low timestamp bits, control.csv present
    features: list[FeatureRecord] = field(default_factory=list)
    control: list[dict[str, str]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    config: dict[str, Any] | None = None
    summary: dict[str, Any] | None = None
    warnings: list[str] = field(default_factory=list)


def features_from_json(row: Mapping[str, Any]) -> LineFeatures | FeaturesLost:
    """A ``features.jsonl`` row (``RunRecorder.frame``) back into the feature result it was written from."""
    t = float(row["t"])
    if "h" in row and row["h"] is not None:
        h = np.asarray(row["h"], dtype=float).reshape(-1, 3)
        u = np.asarray(row["U"], dtype=float)
        conf = row.get("confidence")
        if conf is not None:
            return LineFeatures(t, h, u, np.asarray(conf, dtype=float))
        return LineFeatures(t, h, u)
    return FeaturesLost(t, str(row.get("lost", "")))


def _read_jsonl(path: Path, warnings: list[str]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    if not path.is_file():
        return out
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            warnings.append(f"{path.name}: line {i + 1} is not JSON (cut by a crash?); skipped")
    return out


def _read_csv(path: Path, warnings: list[str]) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="", encoding="utf-8", errors="replace") as fh:
        rows = list(csv.DictReader(fh))
    good = [r for r in rows if None not in r and all(v is not None for v in r.values())]
    if len(good) != len(rows):
        warnings.append(f"{path.name}: {len(rows) - len(good)} incomplete row(s) skipped")
    return good


def _read_json(path: Path, warnings: list[str]) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        data: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        warnings.append(f"{path.name}: not readable JSON ({exc}); ignored")
        return None
    return data


def _read_features(folder: Path, warnings: list[str]) -> list[FeatureRecord]:
    """``frames.csv`` (the wall time of arrival) beside ``features.jsonl`` (the features), row by row."""
    frames = _read_csv(folder / "frames.csv", warnings)
    feats = _read_jsonl(folder / "features.jsonl", warnings)
    if len(frames) != len(feats):
        warnings.append(
            f"frames.csv has {len(frames)} rows, features.jsonl {len(feats)}: "
            f"using the first {min(len(frames), len(feats))}"
        )
    out: list[FeatureRecord] = []
    for fr, fj in zip(frames, feats):
        try:
            out.append(FeatureRecord(float(fr["t_wall"]), features_from_json(fj), fj.get("seq")))
        except (KeyError, ValueError, TypeError) as exc:
            warnings.append(f"features: a bad row skipped ({exc!r})")
    return out


def load_run(path: str | Path, progress: Progress = None) -> RunData:
    """A run folder (``flight.tlog`` + the other files) or a bare ``.tlog`` file."""
    p = Path(path)
    if p.is_dir():
        tlog = p / TLOG_NAME
        if not tlog.is_file():
            tlogs = sorted(p.glob("*.tlog"))
            if not tlogs:
                raise FileNotFoundError(f"{p}: no {TLOG_NAME} (or any .tlog) in this folder")
            tlog = tlogs[0]
        folder: Path | None = p
    elif p.is_file():
        tlog, folder = p, None
    else:
        raise FileNotFoundError(f"{p}: no such run folder or tlog")
    records, stats = read_tlog_file(tlog, progress)
    run = RunData(p, tlog, records, stats, run_folder=folder is not None and (folder / "control.csv").is_file())
    if stats.bad_spans:
        run.warnings.append(f"{tlog.name}: {stats.describe()}")
    if folder is None:
        return run
    w = run.warnings
    run.features = _read_features(folder, w)
    run.control = _read_csv(folder / "control.csv", w)
    run.events = _read_jsonl(folder / "events.jsonl", w)
    run.config = _read_json(folder / "config.json", w)
    run.summary = _read_json(folder / "summary.json", w)
    return run


__all__ = ["FeatureRecord", "RunData", "features_from_json", "load_run"]

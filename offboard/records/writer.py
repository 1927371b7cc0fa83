"""Flight records: one run folder per run.

Contents of a run folder (all written as the run goes, flushed at least every ``flush_interval`` s,
default 0.5 s, so a crash or SIGKILL loses at most the last second and leaves readable files):

- ``flight.tlog`` - every MAVLink packet in and out, in the QGroundControl/MAVProxy telemetry-log
  format: an 8-byte big-endian Unix time in microseconds before each raw packet. The two low bits of
  the timestamp carry the direction, as pymavlink exposes them in ``msg._link``: 0 = received from
  the vehicle, 1 = sent by the app. Read it with ``mavutil.mavlink_connection(path)`` or
  ``mavlogdump.py flight.tlog``.
- ``frames.csv`` - one row per camera frame/feature result: frame time (vehicle clock), sequence
  number, wall time of arrival, line count, status and the time taken by extraction.
- ``features.jsonl`` - the extracted features of each frame (``h`` and ``U`` in the body frame) or the
  reason they were lost.
- ``control.csv`` - one row per control step: controller output and the setpoint sent.
- ``events.jsonl`` - state-machine transitions, refusals and failsafes, with their reasons.
- ``config.json`` (+ ``config.toml`` copies of the source files when known) - the config used.
- ``summary.json`` - written at the end of the run.

``flush`` moves Python's buffers to the OS (that is what survives SIGKILL); ``close`` also fsyncs.
"""

from __future__ import annotations

import contextlib
import csv
import functools
import io
import json
import logging
import math
import re
import shutil
import struct
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, is_dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

log = logging.getLogger(__name__)
R = TypeVar("R")

TLOG_NAME = "flight.tlog"
LINK_IN, LINK_OUT = 0, 1

FRAME_COLUMNS = ("t", "seq", "t_wall", "lines", "status", "extract_ms")
CONTROL_COLUMNS = (
    "t",
    "phase",
    "thrust",
    "tau_x",
    "tau_y",
    "tau_z",
    "torque_x",
    "torque_y",
    "torque_z",
    "sp_0",
    "sp_1",
    "sp_2",
    "sp_3",
    "status",
    "x",
    "y",
    "z",
    "delta1_norm",
)


def new_run_dir(base: str | Path, name: str | None = None) -> Path:
    """A fresh folder ``base/<UTC time>[-name][-n]``, created."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    stem = f"{stamp}-{name}" if name else stamp
    base = Path(base)
    for n in range(1000):
        p = base / (stem if n == 0 else f"{stem}-{n}")
        try:
            p.mkdir(parents=True, exist_ok=False)
            return p
        except FileExistsError:
            continue
    raise FileExistsError(f"cannot create a run folder under {base}")


_TLOG_STAMP = struct.Struct(">Q")
# a control.csv row: t, phase, thrust, tau (3), torque (3), setpoint (4), status, position (3), |delta1|
_CONTROL_ROW = "%.6f,%s," + "%.6g," * 11 + "%s," + "%.4f," * 3 + "%s\r\n"
_CSV_PLAIN = re.compile(r"[^,\"\r\n]*")


def _plain(text: Any) -> bool:
    """A text field csv.writer writes as it is (no quotes)."""
    return isinstance(text, str) and _CSV_PLAIN.fullmatch(text) is not None


def tlog_record(packet: bytes, t_wall: float, link: int = LINK_IN) -> bytes:
    """One tlog entry: ``>Q`` microseconds (low two bits = link) followed by the packet."""
    usec = (int(t_wall * 1e6) & ~3) | (link & 3)
    return _TLOG_STAMP.pack(usec) + packet


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if is_dataclass(x) and not isinstance(x, type):
        return {k: _jsonable(v) for k, v in asdict(x).items()}
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def _degrades(method: Callable[..., R]) -> Callable[..., R | None]:
    """A recorder method that cannot stop the flight: a failed write (a full disk, a folder made read-only)
    stops the recording once, with one log line (``RunRecorder.failed`` says why); later calls do nothing."""

    @functools.wraps(method)
    def guarded(self: RunRecorder, *args: Any, **kwargs: Any) -> R | None:
        if self.failed is not None:
            return None
        try:
            return method(self, *args, **kwargs)
        except OSError as exc:
            self._stop_recording(exc)
            return None

    return guarded


class RunRecorder:
    """Writes one run folder. Not thread-safe: call it from the event loop. A write that fails (a full disk)
    stops the recording, never the flight: what was flushed before stays readable."""

    def __init__(self, folder: str | Path, *, flush_interval: float = 0.5) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.flush_interval = flush_interval
        self._tlog = open(self.folder / TLOG_NAME, "ab")
        self._frames_fh = open(self.folder / "frames.csv", "a", newline="", encoding="utf-8")
        self._features = open(self.folder / "features.jsonl", "a", encoding="utf-8")
        self._control_fh = open(self.folder / "control.csv", "a", newline="", encoding="utf-8")
        self._events = open(self.folder / "events.jsonl", "a", encoding="utf-8")
        self._frames = csv.writer(self._frames_fh)
        self._control = csv.writer(self._control_fh)
        if self._frames_fh.tell() == 0:
            self._frames.writerow(FRAME_COLUMNS)
        if self._control_fh.tell() == 0:
            self._control.writerow(CONTROL_COLUMNS)
        self._files: list[io.IOBase] = [self._tlog, self._frames_fh, self._features, self._control_fh, self._events]
        self._last_flush = time.monotonic()
        self.packets_in = 0
        self.packets_out = 0
        self.closed = False
        self.failed: str | None = None  # why the recording stopped, if it did

    # -- writers ----------------------------------------------------------------------------------
    @_degrades
    def packet(self, direction: str, packet: bytes, t_wall: float) -> None:
        """The link's recorder callback."""
        if self.closed:
            return
        if direction == "out":
            link = LINK_OUT
            self.packets_out += 1
        else:
            link = LINK_IN
            self.packets_in += 1
        self._tlog.write(tlog_record(packet, t_wall, link))
        self.flush_if_due()

    __call__ = packet

    @_degrades
    def frame(
        self, features: Any, *, seq: int | None = None, t_wall: float | None = None, extract_ms: float | None = None
    ) -> None:
        """A feature result (``LineFeatures`` or ``FeaturesLost``) of one frame."""
        if self.closed:
            return
        t_wall = time.time() if t_wall is None else t_wall
        h = getattr(features, "h", None)
        lines = int(h.shape[0]) if isinstance(h, np.ndarray) else 0
        status = "ok" if h is not None else f"lost: {getattr(features, 'reason', '?')}"
        self._frames.writerow(
            (
                f"{features.t:.6f}",
                "" if seq is None else seq,
                f"{t_wall:.6f}",
                lines,
                status,
                "" if extract_ms is None else f"{extract_ms:.3f}",
            )
        )
        row: dict[str, Any] = {"t": features.t, "seq": seq}
        if h is not None:
            row["h"] = _jsonable(h)
            row["U"] = _jsonable(getattr(features, "U", None))
            conf = getattr(features, "confidence", None)
            if conf is not None and len(conf):
                row["confidence"] = _jsonable(conf)
        else:
            row["lost"] = getattr(features, "reason", "")
        self._features.write(json.dumps(row) + "\n")
        self.flush_if_due()

    @_degrades
    def control(
        self,
        t: float,
        phase: str,
        output: Any,
        setpoint: Iterable[float] | None,
        position: np.ndarray | None = None,
    ) -> None:
        """One control step: vehicle time, phase, controller output, the 4 setpoint values sent
        (rates + throttle, or torque + thrust), the vehicle's NED position and |delta1| when known."""
        if self.closed:
            return
        nan3 = (math.nan,) * 3
        tau = np.asarray(getattr(output, "tau", nan3), dtype=float).tolist()  # floats: formatted faster
        torque = np.asarray(getattr(output, "torque", nan3), dtype=float).tolist()
        sp = list(setpoint) if setpoint is not None else []
        sp = (sp + [math.nan] * 4)[:4]
        pos = nan3 if position is None else np.asarray(position, dtype=float).tolist()
        d1 = getattr(getattr(getattr(output, "law", None), "primary", None), "delta1", None)
        status = getattr(output, "status", "")
        numbers = (float(getattr(output, "thrust", math.nan)), *tau, *torque, *map(float, sp))
        d1_text = "" if d1 is None else f"{math.hypot(*np.asarray(d1, dtype=float).tolist()):.6g}"  # |delta1|
        if _plain(phase) and _plain(status):
            # the row csv.writer would write (no field to quote), in one formatting: a row every step
            self._control_fh.write(_CONTROL_ROW % (t, phase, *numbers, status, *pos, d1_text))
        else:
            self._control.writerow(
                (f"{t:.6f}", phase, *[f"{v:.6g}" for v in numbers], status, *[f"{v:.4f}" for v in pos], d1_text)
            )
        self.flush_if_due()

    @_degrades
    def event(self, kind: str, **fields: Any) -> None:
        if self.closed:
            return
        row = {"t_wall": time.time(), "event": kind, **_jsonable(fields)}
        self._events.write(json.dumps(row) + "\n")
        self.flush_if_due()

    @_degrades
    def config(self, settings: Any, sources: Iterable[str | Path] = (), flown: Mapping[str, Any] | None = None) -> None:
        """The config used: ``config.json`` from the settings (+ ``flown``: what flew, e.g. the effective
        settings, scenario, controller and estimator, under that key), and copies of the TOML sources."""
        data = _jsonable(settings)
        if flown is not None and isinstance(data, dict):
            data = {**data, "flown": _jsonable(flown)}
        (self.folder / "config.json").write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
        for i, src in enumerate(sources):
            src = Path(src)
            if src.is_file():
                name = "config.toml" if i == 0 else f"config-{i}-{src.name}"
                shutil.copyfile(src, self.folder / name)

    @_degrades
    def summary(self, summary: Any) -> None:
        (self.folder / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2) + "\n", encoding="utf-8")

    # -- durability -------------------------------------------------------------------------------
    def flush_if_due(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_interval:
            self.flush()

    @_degrades
    def flush(self) -> None:
        if self.closed:
            return
        for f in self._files:
            f.flush()
        self._last_flush = time.monotonic()

    async def flush_periodically(self) -> None:
        """Run as a task so that data reaches the OS even when nothing new is written."""
        import asyncio

        while not self.closed:
            await asyncio.sleep(self.flush_interval)
            self.flush()

    def _stop_recording(self, exc: OSError) -> None:
        self.failed = f"{exc.strerror or exc} ({exc.filename or self.folder})"
        log.error("recording stopped: %s; the flight goes on without a record", self.failed)
        for f in self._files:
            with contextlib.suppress(OSError):
                f.close()
        self.closed = True

    def discard(self) -> None:
        """Close and remove the run folder: for a run that never started (its link could not open)."""
        self.close()
        shutil.rmtree(self.folder, ignore_errors=True)

    @_degrades
    def close(self) -> None:
        if self.closed:
            return
        import os

        self.flush()
        if self.closed:  # the flush failed: the recording has stopped
            return
        for f in self._files:
            try:
                os.fsync(f.fileno())
            except OSError:
                pass
            f.close()
        self.closed = True

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

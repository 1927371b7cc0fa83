"""Replay of flight records: the recorded telemetry and features, in recorded order, through the app's code.

A run folder (``offboard.records.writer``) holds every packet in and out (``flight.tlog``), the feature result of
every frame (``features.jsonl`` + ``frames.csv``, with their wall time of arrival), every control step
(``control.csv``: its vehicle-time stamp and the mission phase), the events and the config. The app is one
asyncio thread: a packet is recorded, then parsed and handed to the estimator, synchronously; a setpoint is
recorded when it is sent, right after the control step that made it. So the *file order* of the tlog is
the order in which the app's estimator saw the telemetry and made each setpoint, and the wall times
interleave the feature results and events with it. Replay walks that merged sequence:

- each received packet goes through ``offboard.app.app.Telemetry`` (the app's own parser) into the estimator
  (``TelemetryEstimator`` like the app's default, or ``estimator.telemetry.EkfTelemetryEstimator``);
- each feature result becomes the controller's latest features, as in the app's features slot;
- each recorded setpoint is a control step: the phase it was made in comes from ``control.csv``, and the
  app's own step (``offboard.core.step.ControlStep``: the controller, the take-off/hold law ``PoseHold`` and the
  conversion ``setpoint`` + ``setpoint_message``) re-computes it with the same controller class
  (``IbvsController``); the message is re-encoded with the recorded sender, sequence number and stamp and
  compared byte for byte with the recorded packet.

What to replay with comes from the record: config.json's ``flown`` section (written by the app) holds the
effective settings, the scenario (name, path, tables), the controller's class and parameters and the
estimator's kind and config, so a record replays without ``--scenario`` / ``--estimator`` (those, and
``controller=``, remain overrides). Records made before ``flown`` existed need them as before.

With the recorded config the replayed packets are identical; with ``overrides`` (another gain, lead time,
filter setting ...) the difference is the effect of that change on the recorded inputs (open loop: the
recorded vehicle does not respond to the new setpoints).

A tlog without a run folder (QGroundControl, MAVProxy) has no features and no phases: the estimator alone
is replayed on its IMU / attitude / velocity messages and compared with the autopilot's own estimate.

Pure computation over loaded records; :func:`load_run` and :func:`write_replay` are the file edges.
"""

from __future__ import annotations

import csv
import dataclasses
import heapq
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from estimator.passthrough import TelemetryEstimator
from offboard.app.flight_record import SCENARIO_TABLES
from offboard.app.settings import AppSettings, LinkSettings
from offboard.app.telemetry import GCS_OR_COMPANION_TYPES, Telemetry, TelemetryListener
from offboard.core.config import ConfigError, Fields
from offboard.core.estimate import VehicleState
from offboard.core.features import FeaturesLost, LineFeatures
from offboard.core.geometry import quat_to_rot, rot_to_euler
from offboard.core.mission import MissionConfig
from offboard.core.setpoints import SetpointConfig
from offboard.core.step import ControlStep
from offboard.core.takeoff import HoldGains
from offboard.records.stamps import ms_to_s
from offboard.records.tlog import TlogRecord, TlogStats, read_tlog_file
from offboard.records.writer import LINK_IN, LINK_OUT, TLOG_NAME

SETPOINT_TYPES = ("SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET")
IBVS_CONTROLLER = "offboard.core.control.IbvsController"
Progress = Callable[[float], None] | None


# -- loading ---------------------------------------------------------------------------------------------


@dataclass
class FeatureRecord:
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


def _features_from_json(row: Mapping[str, Any]) -> LineFeatures | FeaturesLost:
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
    out = []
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
        folder = p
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
    frames = _read_csv(folder / "frames.csv", w)
    feats = _read_jsonl(folder / "features.jsonl", w)
    if len(frames) != len(feats):
        w.append(
            f"frames.csv has {len(frames)} rows, features.jsonl {len(feats)}: "
            f"using the first {min(len(frames), len(feats))}"
        )
    for fr, fj in zip(frames, feats):
        try:
            run.features.append(FeatureRecord(float(fr["t_wall"]), _features_from_json(fj), fj.get("seq")))
        except (KeyError, ValueError, TypeError) as exc:
            w.append(f"features: a bad row skipped ({exc!r})")
    run.control = _read_csv(folder / "control.csv", w)
    run.events = _read_jsonl(folder / "events.jsonl", w)
    for name in ("config.json", "summary.json"):
        f = folder / name
        if f.is_file():
            try:
                data = json.loads(f.read_text(encoding="utf-8"))
            except json.JSONDecodeError as exc:
                w.append(f"{name}: not readable JSON ({exc}); ignored")
                continue
            if name == "config.json":
                run.config = data
            else:
                run.summary = data
    return run


# -- config: recorded + overrides --------------------------------------------------------------------------


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``, table by table (as ``extends`` merges TOML files)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def merge_overrides(
    config: Mapping[str, Any] | None,
    overrides: Iterable[Mapping[str, Any]] = (),
    base: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """``base`` (e.g. a scenario the record does not carry), then the recorded ``config``, then ``overrides``.
    Without ``base``, the scenario the record says it flew (config.json ``flown.scenario.tables``) is the base."""
    out: dict[str, Any] = json.loads(json.dumps(config or {}))  # deep copy of plain JSON data
    if base is None:
        sc = flown_record(out).get("scenario")
        tables = sc.get("tables") if isinstance(sc, Mapping) else None
        base = tables if isinstance(tables, Mapping) else None
    if base:
        out = deep_merge(json.loads(json.dumps(base)), out)
    for o in overrides:
        out = deep_merge(out, o)
    return out


def parse_assignment(text: str) -> dict[str, Any]:
    """``gains.k1=0.5`` -> ``{"gains": {"k1": 0.5}}`` (the value is TOML/JSON: numbers, lists, strings)."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: expected TABLE.KEY=VALUE, e.g. gains.k1=0.5")
    try:
        parsed: Any = json.loads(value)
    except json.JSONDecodeError:
        low = value.strip().lower()
        parsed = {"true": True, "false": False}.get(low, value.strip().strip('"'))
    out: dict[str, Any] = {}
    node = out
    parts = key.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = parsed
    return out


def _is_settings_dump(cfg: Mapping[str, Any]) -> bool:
    """config.json written from an ``AppSettings`` object (not from the TOML tables)."""
    return isinstance(cfg.get("setpoints"), Mapping) and isinstance(cfg.get("mission"), Mapping)


def _dataclass_from(
    cls: type, data: Mapping[str, Any], arrays: tuple[str, ...] = (), tuples: tuple[str, ...] = ()
) -> Any:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"config {cls.__name__}: unknown field(s) {', '.join(sorted(unknown))}")
    kw: dict[str, Any] = {}
    for k, v in data.items():
        if k in arrays and v is not None:
            v = np.asarray(v, dtype=float)
        elif k in tuples and isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        kw[k] = v
    try:
        return cls(**kw)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"config {cls.__name__}: {exc}") from None


def settings_from_config(cfg: Mapping[str, Any]) -> AppSettings:
    """The ``AppSettings`` of a run from its config.json: the TOML tables (``[link]``, ``[app]`` ...) or a
    dump of the settings object itself."""
    quiet = dict(records_dir=None, status=False, handle_signals=False)
    if not _is_settings_dump(cfg):
        return AppSettings.from_config(cfg, "config.json", **quiet)
    kw: dict[str, Any] = {}
    for k, v in cfg.items():
        if k == "link":
            kw[k] = _dataclass_from(LinkSettings, v)
        elif k == "setpoints":
            kw[k] = _dataclass_from(SetpointConfig, v, arrays=("rate_lead_time", "torque_full_scale"))
        elif k == "mission":
            kw[k] = _dataclass_from(MissionConfig, v, tuples=("streams", "start_position"))
        elif k == "hold_gains":
            kw[k] = _dataclass_from(HoldGains, v)
        elif k == "inertia":
            kw[k] = np.asarray(v, dtype=float)
        elif k in ("records_dir", "run_name", "config_sources", "config_data", "wall_timeout", "flown"):
            continue
        elif k in SCENARIO_TABLES:  # a scenario merged in (--scenario): the controller's, not the app's
            continue
        else:
            kw[k] = v
    kw.update(quiet)
    names = {f.name for f in dataclasses.fields(AppSettings)}
    unknown = set(kw) - names
    if unknown:
        raise ConfigError(f"config: unknown settings field(s) {', '.join(sorted(unknown))}")
    try:
        return AppSettings(**kw)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"config: {exc}") from None


def flown_record(cfg: Mapping[str, Any] | None) -> Mapping[str, Any]:
    """config.json's ``flown`` (what the app recorded as flown: settings, scenario, controller, estimator), or {}."""
    f = cfg.get("flown") if isinstance(cfg, Mapping) else None
    return f if isinstance(f, Mapping) else {}


_NOT_REPLAYED = ("records_dir", "run_name", "status", "status_interval", "handle_signals", "config_sources",
                 "config_data", "wall_timeout", "scenario")  # fmt: skip


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return a is not None and b is not None and np.shape(a) == np.shape(b) and bool(np.array_equal(a, b))
    return bool(a == b)


def _code_settings(wanted: Any, from_config: Any, flown: Any, top: bool = True) -> Any:
    """``wanted`` with each field the app had set in code (``flown`` differs from what the recorded config
    alone gives, ``from_config``) taken from ``flown`` - unless an override changed that field."""
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(flown):
        if top and f.name in _NOT_REPLAYED:
            continue
        e, r, o = getattr(flown, f.name), getattr(from_config, f.name), getattr(wanted, f.name)
        if dataclasses.is_dataclass(e) and not isinstance(e, type) and type(e) is type(r) is type(o):
            sub = _code_settings(o, r, e, top=False)
            if sub is not o:
                kw[f.name] = sub
        elif not _same(e, r) and _same(o, r):
            kw[f.name] = e
    if not kw:
        return wanted
    try:
        return replace(wanted, **kw)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"config: the recorded settings with the overrides: {exc}") from None


def replay_settings(
    config: Mapping[str, Any] | None, cfg: Mapping[str, Any], base: Mapping[str, Any] | None
) -> AppSettings:
    """The settings the run flew with, overrides applied: ``cfg`` (the recorded config + ``overrides``) through
    :func:`settings_from_config`, plus what the app set in code after reading its config (``flown.settings``)."""
    settings = settings_from_config(cfg)
    flown = flown_record(config).get("settings")
    if not isinstance(flown, Mapping) or not config or _is_settings_dump(config):
        return settings
    recorded = settings_from_config(merge_overrides(config, (), base))
    return _code_settings(settings, recorded, settings_from_config(flown))


def controller_from_record(flown: Mapping[str, Any], cfg: Mapping[str, Any]) -> Any | None:
    """``IbvsController`` rebuilt from config.json's ``flown.controller`` (gains, target, model,
    feature_timeout, hold gains; ``cfg``'s ``[gains]`` on top of the recorded gains); None if not recorded."""
    c = flown.get("controller")
    if not isinstance(c, Mapping) or c.get("class") != IBVS_CONTROLLER:
        return None
    from offboard.core.control import ControlTarget, Gains, IbvsController, ModelParams
    from offboard.core.control import HoldGains as ControllerHoldGains

    try:
        over = cfg.get("gains") if isinstance(cfg.get("gains"), Mapping) else {}
        gains = Gains.from_fields(Fields({**c["gains"], **over}, "gains", "config: "))
        t, m = c["target"], c["model"]
        q0 = t.get("q_start_world")
        target = ControlTarget(
            np.asarray(t["q_star_world"], dtype=float),
            float(t["v_d"]),
            float(t.get("ramp_time", 0.0)),
            None if q0 is None else np.asarray(q0, dtype=float),
            float(t.get("t0", 0.0)),
        )
        model = ModelParams(float(m["mass"]), float(m["gravity"]), np.asarray(m["inertia"], dtype=float))
        hold = ControllerHoldGains(**c.get("hold", {}))
        return IbvsController(gains, target, model, float(c.get("feature_timeout", 0.5)), hold)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"config.json flown.controller: {exc!r}") from None


def _with_recorded_extras(ctl: Any, flown: Mapping[str, Any]) -> Any:
    """A controller built from scenario tables, with the recorded parameters the scenario does not hold."""
    c = flown.get("controller")
    if ctl is None or not isinstance(c, Mapping) or c.get("class") != IBVS_CONTROLLER:
        return ctl
    from offboard.core.control import HoldGains as ControllerHoldGains

    if "feature_timeout" in c:
        ctl.feature_timeout = float(c["feature_timeout"])
    if isinstance(c.get("hold"), Mapping):
        ctl.hold = ControllerHoldGains(**c["hold"])
    return ctl


def _touches(overrides: Iterable[Mapping[str, Any]], tables: tuple[str, ...]) -> bool:
    return any(k in o for o in overrides for k in tables)


def scenario_from_config(cfg: Mapping[str, Any]) -> Any | None:
    """The controller's part of a ``Scenario`` (vehicle, target, set point, gains) from the tables of a config
    (``[vehicle]``, ``[target]``, ``[setpoint]``, ``[gains]``); None if the config has no scenario. The other
    fields (initial state, perturbations, sensing, sim) are not needed here and are left None."""
    if not all(isinstance(cfg.get(k), Mapping) for k in ("vehicle", "target", "setpoint", "gains")):
        return None
    from offboard.core.control import Gains
    from offboard.core.scenario import Scenario, SetPoint, Target
    from offboard.core.vehicle import VehicleParams

    src = "config: "
    head = cfg.get("scenario")
    return Scenario(
        name=str(head.get("name", "replay")) if isinstance(head, Mapping) else "replay",
        path=Path("config.json"),
        description=str(head.get("description", "")) if isinstance(head, Mapping) else "",
        duration=0.0,
        vehicle=VehicleParams.from_fields(Fields(cfg["vehicle"], "vehicle", src)),
        perturbations=None,  # type: ignore[arg-type]
        target=Target.from_fields(Fields(cfg["target"], "target", src)),
        setpoint=SetPoint.from_fields(Fields(cfg["setpoint"], "setpoint", src)),
        gains=Gains.from_fields(Fields(cfg["gains"], "gains", src)),
        initial=None,  # type: ignore[arg-type]
        sensing=None,  # type: ignore[arg-type]
        sim=None,  # type: ignore[arg-type]
    )


def controller_from_config(cfg: Mapping[str, Any]) -> Any | None:
    """``IbvsController(gains, control_target, model)`` of the config's scenario, as the app is given it
    (None without a scenario)."""
    from offboard.core.control import IbvsController

    sc = scenario_from_config(cfg)
    return None if sc is None else IbvsController(sc.gains, sc.control_target(), sc.model())


def estimator_from_config(kind: str, cfg: Mapping[str, Any]) -> Any:
    """The app's estimator: ``TelemetryEstimator`` (pass-through, the app's default) or the EKF behind the
    app's interface (``estimator.telemetry.EkfTelemetryEstimator``) with the config's ``[estimator]`` table
    (gravity defaulting to ``[vehicle] gravity``)."""
    if kind == "telemetry":
        return TelemetryEstimator()
    if kind == "ekf":
        from estimator.config import EstimatorConfig
        from estimator.telemetry import EkfTelemetryEstimator

        gravity = None
        if isinstance(cfg.get("vehicle"), Mapping) and "gravity" in cfg["vehicle"]:
            gravity = float(cfg["vehicle"]["gravity"])
        table = cfg.get("estimator", {})
        return EkfTelemetryEstimator(
            EstimatorConfig.from_fields(Fields(table, "estimator", "config: "), gravity=gravity)
        )
    raise ConfigError(f"estimator {kind!r}: expected 'telemetry' or 'ekf'")


# -- what the app's Telemetry parser hands on -----------------------------------------------------------------


class _ReplayListener(TelemetryListener):
    """``offboard.app.app.Telemetry`` -> the replay: samples to the estimator; ACKs and parameters kept (the
    mission is not replayed, its phases come from control.csv); the clock is the record's wall time."""

    def __init__(self, mission: MissionConfig, estimator: Any) -> None:
        self.cfg = mission
        self.estimator = estimator
        self.now = 0.0
        self.params: list[tuple[str, float]] = []
        self.acks: list[tuple[int, int]] = []

    def time(self) -> float:
        return self.now

    def on_sample(self, sample: Any, state: bool) -> None:
        self.estimator.handle(sample)

    def on_ack(self, command: int, result: int) -> None:
        self.acks.append((command, result))

    def on_param(self, name: str, value: float) -> None:
        self.params.append((name, value))

    def hover_thrust(self) -> float | None:
        """The hover throttle the mission took from the autopilot's parameter (as ``OffboardMission``)."""
        for name, value in self.params:
            if name in self.cfg.hover_params() and 0.0 < value < 1.0 and math.isfinite(value):
                return float(value)
        return None


# -- the replay ------------------------------------------------------------------------------------------


def setpoint_values(msg: Any) -> tuple[float, float, float, float]:
    """The four recorded numbers of a setpoint message (rates + throttle, or 4 controls)."""
    if msg.get_type() == "SET_ATTITUDE_TARGET":
        return (float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate), float(msg.thrust))
    c = list(msg.controls)
    return (float(c[0]), float(c[1]), float(c[2]), float(c[3]))


def setpoint_stamp(msg: Any) -> float:
    if msg.get_type() == "SET_ATTITUDE_TARGET":
        return ms_to_s(msg.time_boot_ms)
    return msg.time_usec * 1e-6


_DECODER = mavlink.MAVLink(None)


def encode_like(msg: Any, recorded: TlogRecord) -> bytes:
    """``msg`` packed as the recorded packet's sender would have: same sysid, compid, sequence, version."""
    rm = recorded.msg
    mav = mavlink.MAVLink(None, srcSystem=rm.get_srcSystem(), srcComponent=rm.get_srcComponent())
    mav.seq = rm.get_seq()
    return bytes(msg.pack(mav, force_mavlink1=recorded.raw[0] == 0xFE))


@dataclass
class ReplayStep:
    index: int
    t_wall: float
    stamp: float
    phase: str
    recorded: tuple[float, float, float, float]
    replayed: tuple[float, float, float, float] | None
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
    overrides: list[dict[str, Any]]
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
            rec = np.array([s.recorded for s in comparable])
            rep = np.array([s.replayed for s in comparable])
            d = rep - rec
            out["max_abs_diff"] = np.abs(d).max(axis=0).tolist()
            out["rms_diff"] = np.sqrt(np.mean(d**2, axis=0)).tolist()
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
        if self.estimator_points:
            est = np.array([p.estimate for p in self.estimator_points])
            ref = np.array([p.reference for p in self.estimator_points])
            d = est - ref
            d[:, :3] = (d[:, :3] + math.pi) % (2.0 * math.pi) - math.pi
            ok = np.all(np.isfinite(d), axis=1)
            if ok.any():
                dd = d[ok]
                out["estimator_vs_autopilot"] = {
                    "points": int(ok.sum()),
                    "rms_attitude_deg": np.degrees(np.sqrt(np.mean(dd[:, :3] ** 2, axis=0))).tolist(),
                    "rms_velocity_ned_m_s": np.sqrt(np.mean(dd[:, 3:] ** 2, axis=0)).tolist(),
                    "max_attitude_deg": float(np.degrees(np.abs(dd[:, :3]).max())),
                }
        return out


def _vehicle_of(records: list[TlogRecord]) -> tuple[int, int] | None:
    for r in records:
        if r.type == "HEARTBEAT" and r.msg.type not in GCS_OR_COMPANION_TYPES and r.msg.autopilot != 8:
            return r.msg.get_srcSystem(), r.msg.get_srcComponent()
    return None


def _own_ids(run: RunData, settings: AppSettings) -> tuple[int, int]:
    for r in run.records:
        if r.link == LINK_OUT and r.type in SETPOINT_TYPES:
            return r.msg.get_srcSystem(), r.msg.get_srcComponent()
    return settings.link.sysid, settings.link.compid


def _control_phases(run: RunData, outs: list[TlogRecord]) -> list[tuple[str, str]]:
    """(phase, status) of each recorded setpoint, from the control.csv row with the same stamp, in order
    (rows whose setpoint never reached the wire - no peer yet - have no packet and are skipped)."""
    rows = run.control
    out: list[tuple[str, str]] = []
    j = 0
    last = ("idle", "")
    for r in outs:
        want = setpoint_stamp(r.msg)
        k = j
        found = None
        while k < len(rows):
            try:
                t = float(rows[k]["t"])
            except ValueError:
                k += 1
                continue
            same = (
                round(t * 1000.0) == r.msg.time_boot_ms if r.type == "SET_ATTITUDE_TARGET" else abs(t - want) < 1.5e-6
            )
            if same:
                found = k
                break
            k += 1
        if found is None:
            out.append(last)  # control.csv ends earlier (crash): the phase continues
            continue
        last = (rows[found].get("phase", "idle"), rows[found].get("status", ""))
        out.append(last)
        j = found + 1
    return out


def _leave_snapshots(run: RunData) -> list[tuple[float, np.ndarray | None]]:
    """``(wall time, position or None)`` of each moment the mission's hold position was set: an event that
    carries it (``hold_position``: exact), or the transition into LEAVE (None: the telemetry position then)."""
    out = []
    for e in run.events:
        if "t_wall" not in e:
            continue
        if isinstance(e.get("hold_position"), list) and len(e["hold_position"]) == 3:
            out.append((float(e["t_wall"]), np.asarray(e["hold_position"], dtype=float)))
        elif e.get("event") == "transition" and e.get("dst") == "leave":
            out.append((float(e["t_wall"]), None))
    return sorted(out, key=lambda x: x[0])


def _estimate_tuple(est: VehicleState | None) -> tuple[float, ...]:
    if est is None:
        return ()
    r, p, y = rot_to_euler(est.rotation)
    return (float(r), float(p), float(y), *map(float, est.velocity), *map(float, est.omega))


def _law_figures(out: Any) -> tuple[float, float]:
    law = getattr(out, "law", None)
    primary = getattr(law, "primary", None)
    if primary is None:
        return math.nan, math.nan
    return float(np.linalg.norm(primary.delta1)), float(primary.lyapunov)


def replay(
    run: RunData,
    overrides: Iterable[Mapping[str, Any]] = (),
    *,
    estimator: str | None = None,
    controller: Any = None,
    base: Mapping[str, Any] | None = None,
    progress: Progress = None,
) -> ReplayResult:
    """Replay ``run`` (see the module docstring). ``estimator``: "telemetry" (the app's default) or "ekf";
    default: "telemetry" for a run folder, "ekf" for a foreign tlog. ``controller`` replaces the one built
    from the config (for runs flown with another controller object); ``base`` is merged under the recorded
    config (a scenario, for records whose config.json does not carry one)."""
    overrides = list(overrides)
    cfg = merge_overrides(run.config, overrides, base)
    control_mode = run.run_folder
    flown = flown_record(run.config) if control_mode else {}
    rec_est = flown.get("estimator") if isinstance(flown.get("estimator"), Mapping) else {}
    rec_kind = rec_est.get("kind") if rec_est.get("kind") in ("telemetry", "ekf") else None
    kind = estimator or rec_kind or ("telemetry" if control_mode else "ekf")
    if control_mode:
        settings = replay_settings(run.config, cfg, base)
    else:
        settings = settings_from_config({k: v for k, v in cfg.items() if k in ("vehicle", "estimator", "app")})
        veh = _vehicle_of(run.records)
        if veh is not None:
            settings = replace(settings, link=replace(settings.link, target_system=veh[0], target_component=veh[1]))
    est_cfg = cfg
    if kind == "ekf" and rec_kind == "ekf" and isinstance(rec_est.get("config"), Mapping):
        # the EKF's config as it flew, the [estimator] overrides on top
        table = cfg.get("estimator") if isinstance(cfg.get("estimator"), Mapping) else {}
        est_cfg = {**cfg, "estimator": {**rec_est["config"], **table}}
    est = estimator_from_config(kind, est_cfg)
    ctl = controller
    if ctl is None and control_mode:
        rebuilt = controller_from_record(flown, cfg)
        if rebuilt is not None and base is None and not _touches(overrides, ("vehicle", "target", "setpoint")):
            ctl = rebuilt  # the recorded controller (gains overrides applied)
        else:  # a scenario given (--scenario), or its tables overridden: the controller from the tables
            ctl = _with_recorded_extras(controller_from_config(cfg), flown)
            if ctl is None:
                ctl = rebuilt
    host = _ReplayListener(settings.mission, est)
    tel = Telemetry((settings.link.target_system, settings.link.target_component), host)  # the app's parser
    stepper = ControlStep(settings, ctl)  # the app's control step
    own = _own_ids(run, settings) if control_mode else None
    outs = (
        [
            r
            for r in run.records
            if r.link == LINK_OUT
            and r.type in SETPOINT_TYPES
            and own is not None
            and (r.msg.get_srcSystem(), r.msg.get_srcComponent()) == own
        ]
        if control_mode
        else []
    )
    phases = _control_phases(run, outs) if control_mode else []
    out_index = {id(r): i for i, r in enumerate(outs)}
    hover_summary = (run.summary or {}).get("hover_thrust") if not overrides or not _touches_hover(overrides) else None
    leaves = _leave_snapshots(run) if control_mode else []

    # merged sequence: each stream keeps its own file order (a wall-clock step cannot reorder the tlog);
    # a feature result goes before the first packet recorded after it, a LEAVE snapshot after the packets
    # of its own wall time
    side: list[tuple[float, int, int, Any]] = []
    if control_mode:
        feats = [(f.t_wall, 0, i, f) for i, f in enumerate(run.features)]
        snaps = [(t, 2, i, pos) for i, (t, pos) in enumerate(leaves)]
        side = list(heapq.merge(feats, snaps, key=lambda x: (x[0], x[1])))
    seq: list[tuple[float, int, int, Any]] = []
    j = 0
    for i, r in enumerate(run.records):
        while j < len(side) and (side[j][0] < r.t or (side[j][0] == r.t and side[j][1] == 0)):
            seq.append(side[j])
            j += 1
        seq.append((r.t, 1, i, r))
    seq.extend(side[j:])

    features: Any = None
    hold_position: np.ndarray | None = None
    hold_fresh = False
    holds_guessed = 0
    prev_phase = ""
    steps: list[ReplayStep] = []
    points: list[EstimatorPoint] = []
    fed_f = fed_p = 0
    ref_att: tuple[float, float, float] | None = None
    ref_vel: tuple[float, float, float] | None = None
    last_point_t = -math.inf
    n = len(seq)
    for k, (t_wall, kind_i, _i, item) in enumerate(seq):
        if progress is not None and k % 2000 == 0:
            progress(k / max(n, 1))
        host.now = t_wall
        if kind_i == 0:
            features = item.features
            fed_f += 1
            continue
        if kind_i == 2:
            if item is not None:
                hold_position = item.copy()
            else:
                hold_position = None if tel.position is None else np.asarray(tel.position, dtype=float).copy()
            hold_fresh = True
            continue
        r: TlogRecord = item
        incoming = r.link == LINK_IN if control_mode else True
        if incoming:
            if control_mode and own is not None and (r.msg.get_srcSystem(), r.msg.get_srcComponent()) == own:
                continue
            tel(r.msg)
            fed_p += 1
            if not control_mode:
                if r.type == "ATTITUDE_QUATERNION":
                    q = np.array([r.msg.q1, r.msg.q2, r.msg.q3, r.msg.q4])
                    if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5:
                        ref_att = tuple(float(x) for x in rot_to_euler(quat_to_rot(q / np.linalg.norm(q))))
                    e = est.estimate()
                    t_att = ms_to_s(r.msg.time_boot_ms)
                    if e is not None and t_att - last_point_t >= 0.02 - 1e-9:
                        last_point_t = t_att
                        v_ned = e.rotation @ e.velocity
                        eul = tuple(float(x) for x in rot_to_euler(e.rotation))
                        points.append(
                            EstimatorPoint(
                                t_att,
                                (*eul, *map(float, v_ned)),
                                (*(ref_att or (math.nan,) * 3), *(ref_vel or (math.nan,) * 3)),
                            )
                        )
                elif r.type == "LOCAL_POSITION_NED":
                    ref_vel = (float(r.msg.vx), float(r.msg.vy), float(r.msg.vz))
            continue
        idx = out_index.get(id(r))
        if idx is None:
            continue
        phase, status = phases[idx]
        if phase != prev_phase:
            if phase == "hover" and not hold_fresh:
                # the mission set its hold position (armed before take-off: in the air) without an event
                # saying where: the telemetry position now is the best guess (exact for a vehicle at rest)
                hold_position = None if tel.position is None else np.asarray(tel.position, dtype=float).copy()
                holds_guessed += 1
            hold_fresh = False
            prev_phase = phase
        hover = hover_summary if hover_summary is not None else host.hover_thrust()
        if hover is None:
            hover = settings.setpoints.hover_thrust
        e = est.estimate()
        if phase == "servo" and ctl is None:  # nothing to re-compute them with
            steps.append(ReplayStep(idx, r.t, setpoint_stamp(r.msg), phase, setpoint_values(r.msg), None, False,
                                    status, estimate=_estimate_tuple(e), error="no controller"))  # fmt: skip
            continue
        res = stepper.step(e, phase, features, tel.position, tel.velocity_ned, hold_position, hover, tel.vehicle_time)
        recorded = setpoint_values(r.msg)
        replayed = None
        identical = False
        if res.message is not None:
            buf = encode_like(res.message, r)
            identical = buf == r.raw
            replayed = setpoint_values(_DECODER.decode(bytearray(buf)))  # as the vehicle would read it
        d1, lyap = _law_figures(res.output)
        steps.append(
            ReplayStep(idx, r.t, setpoint_stamp(r.msg), phase, recorded, replayed, identical,
                       getattr(res.output, "status", status), d1, lyap,
                       float(getattr(res.output, "thrust", math.nan)), _estimate_tuple(e), res.error)
        )  # fmt: skip
    if progress is not None:
        progress(1.0)
    counters = {"controller_errors": stepper.controller_errors, "setpoint_errors": stepper.setpoint_errors,
                "rejected_samples": tel.rejected, "hold_positions_guessed": holds_guessed}  # fmt: skip
    ekf = getattr(est, "ekf", None)
    if ekf is not None:
        counters.update({f"ekf_{k}": v for k, v in dict(ekf.counters).items()})
    warnings = list(run.warnings)
    if control_mode and ctl is None and any(p == "servo" for p, _ in phases):
        warnings.append(
            "the config has no scenario ([vehicle], [target], [setpoint], [gains]) and records no controller: "
            "servo steps are not re-computed (give the scenario: --scenario NAME, or a controller to replay())"
        )
    return ReplayResult(
        steps=steps,
        estimator_points=points,
        mode="control" if control_mode else "estimator",
        estimator=kind,
        hover_thrust=host.hover_thrust() if hover_summary is None else hover_summary,
        overrides=overrides,
        config=cfg,
        features_fed=fed_f,
        packets_fed=fed_p,
        warnings=warnings,
        tlog=run.tlog_stats,
        counters=counters,
    )


def _touches_hover(overrides: Iterable[Mapping[str, Any]]) -> bool:
    for o in overrides:
        app = o.get("app")
        if isinstance(app, Mapping) and ("hover_thrust_default" in app or "hover_thrust_param" in app):
            return True
    return False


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
            for s in result.steps:
                rep = s.replayed if s.replayed is not None else (math.nan,) * 4
                est = s.estimate if s.estimate else (math.nan,) * 9
                w.writerow((
                    s.index, f"{s.t_wall:.6f}", f"{s.stamp:.6f}", s.phase, s.status,
                    *(repr(v) for v in s.recorded), *(repr(v) for v in rep),
                    *(repr(a - b) for a, b in zip(rep, s.recorded)), int(s.identical),
                    repr(s.delta1_norm), repr(s.lyapunov), repr(s.thrust_n), *(repr(v) for v in est), s.error,
                ))  # fmt: skip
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
    p.write_text(json.dumps(_json_safe(result.diff_summary()), indent=2) + "\n", encoding="utf-8")
    paths["diff"] = p
    return paths


def _json_safe(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Mapping):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return _json_safe(x.item())
    return x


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


__all__ = [
    "ReplayResult",
    "ReplayStep",
    "RunData",
    "controller_from_config",
    "controller_from_record",
    "encode_like",
    "flown_record",
    "format_diff",
    "load_run",
    "merge_overrides",
    "parse_assignment",
    "replay",
    "replay_settings",
    "scenario_from_config",
    "settings_from_config",
    "write_replay",
]

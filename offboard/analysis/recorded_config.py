"""The config a flight record flew with, and overrides on top of it.

``config.json`` holds either the TOML tables the app read (``[link]``, ``[app]``, the scenario's ...) or a dump of
the ``AppSettings`` object, and (written by ``offboard.app.app.flight_record``) a ``flown`` section: the effective
settings, the scenario, the controller and the estimator. :func:`merge_overrides` stacks a scenario, the
recorded config and overrides; :func:`replay_settings` makes the ``AppSettings`` of a replay from them.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from offboard.app.settings import AppSettings, LinkSettings
from offboard.core.config import ConfigError, deep_merge
from offboard.core.mission import MissionConfig
from offboard.core.scenario import SCENARIO_TABLES
from offboard.core.setpoints import SetpointConfig
from offboard.core.takeoff import HoldGains

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

CONTROLLER_CLASSES = ("offboard.core.control.IbvsController", "offboard.core.rates_law.RatesController")
ESTIMATOR_KINDS = ("telemetry", "ekf")

D = TypeVar("D", bound="DataclassInstance")


def _table(data: Mapping[str, Any], key: str) -> Mapping[str, Any] | None:
    value = data.get(key)
    return value if isinstance(value, Mapping) else None


@dataclass(frozen=True)
class Flown:
    """config.json's ``flown`` section: what the app recorded as flown. A part the record does not carry is None
    (records made before ``flown`` existed carry none)."""

    settings: Mapping[str, Any] | None = None  # the AppSettings fields, including what was set in code
    scenario_tables: Mapping[str, Any] | None = None  # the scenario's TOML tables
    controller: Mapping[str, Any] | None = None  # an IbvsController's or RatesController's (another class: None)
    estimator_kind: str | None = None  # "telemetry" or "ekf"
    estimator_config: Mapping[str, Any] | None = None  # the EKF's config (EstimatorConfig fields)

    @classmethod
    def of(cls, config: Mapping[str, Any] | None) -> Flown:
        flown = _table(config, "flown") if isinstance(config, Mapping) else None
        if flown is None:
            return cls()
        scenario = _table(flown, "scenario")
        controller = _table(flown, "controller")
        estimator = _table(flown, "estimator") or {}
        kind = estimator.get("kind") if estimator.get("kind") in ESTIMATOR_KINDS else None
        return cls(
            settings=_table(flown, "settings"),
            scenario_tables=None if scenario is None else _table(scenario, "tables"),
            controller=controller if controller is not None and controller.get("class") in CONTROLLER_CLASSES else None,
            estimator_kind=kind,
            estimator_config=_table(estimator, "config") if kind == "ekf" else None,
        )


def _json_copy(data: Mapping[str, Any]) -> dict[str, Any]:
    copy: dict[str, Any] = json.loads(json.dumps(data))  # a deep copy of plain JSON data
    return copy


def merge_overrides(
    config: Mapping[str, Any] | None,
    overrides: Iterable[Mapping[str, Any]] = (),
    base: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """``base`` (e.g. a scenario the record does not carry), then the recorded ``config``, then ``overrides``.
    Without ``base``, the scenario the record says it flew (config.json ``flown.scenario.tables``) is the base."""
    out = _json_copy(config or {})
    if base is None:
        base = Flown.of(out).scenario_tables
    if base:
        out = deep_merge(_json_copy(base), out)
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


def touches(overrides: Iterable[Mapping[str, Any]], tables: tuple[str, ...]) -> bool:
    """Whether an override sets anything in one of ``tables``."""
    return any(k in o for o in overrides for k in tables)


# -- the settings ----------------------------------------------------------------------------------------------


def _is_settings_dump(cfg: Mapping[str, Any]) -> bool:
    """config.json written from an ``AppSettings`` object (not from the TOML tables)."""
    return isinstance(cfg.get("setpoints"), Mapping) and isinstance(cfg.get("mission"), Mapping)


def _dataclass_from(
    cls: type[D], data: Mapping[str, Any], arrays: tuple[str, ...] = (), tuples: tuple[str, ...] = ()
) -> D:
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


_NOT_SETTINGS = ("records_dir", "run_name", "config_sources", "config_data", "wall_timeout", "flown")


def settings_from_config(cfg: Mapping[str, Any]) -> AppSettings:
    """The ``AppSettings`` of a run from its config.json: the TOML tables (``[link]``, ``[app]`` ...) or a
    dump of the settings object itself."""
    quiet: dict[str, Any] = dict(records_dir=None, status=False, handle_signals=False)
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
        elif k in _NOT_SETTINGS or k in SCENARIO_TABLES:  # a scenario merged in (--scenario): the controller's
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


_NOT_REPLAYED = ("records_dir", "run_name", "status", "status_interval", "handle_signals", "config_sources",
                 "config_data", "wall_timeout", "scenario")  # fmt: skip


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return a is not None and b is not None and np.shape(a) == np.shape(b) and bool(np.array_equal(a, b))
    return bool(a == b)


def _code_settings(wanted: D, from_config: D, flown: D, top: bool = True) -> D:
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
    """The settings the run flew with, overrides applied: ``cfg`` (the recorded config + overrides) through
    :func:`settings_from_config`, plus what the app set in code after reading its config (``flown.settings``)."""
    settings = settings_from_config(cfg)
    flown = Flown.of(config).settings
    if flown is None or not config or _is_settings_dump(config):
        return settings
    recorded = settings_from_config(merge_overrides(config, (), base))
    return _code_settings(settings, recorded, settings_from_config(flown))


__all__ = ["Flown", "merge_overrides", "parse_assignment", "replay_settings", "settings_from_config", "touches"]

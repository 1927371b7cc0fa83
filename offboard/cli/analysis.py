"""``offboard replay | plot | report RUN``: the analysis sub-commands over flight records.

``offboard/cli/main.py`` registers them with one call: ``add_subcommands(sub)`` on its sub-parsers object.
Each command is a thin edge over ``offboard.records.reader`` (the run folder read back),
``offboard.analysis.replay``, ``offboard.analysis.report`` and ``offboard.analysis.flightplots``; ``RUN`` is a
run folder written by the app (``runs/<UTC time>-<name>``) or a bare ``.tlog`` (QGroundControl, MAVProxy).
Exit status 0 on success, 2 for a bad argument or config (the message names the option), 1 when a replay
with the recorded config does not reproduce the recorded setpoints.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from offboard.core.config import ConfigError

if TYPE_CHECKING:
    from offboard.records.reader import RunData

EXIT_BAD_ARGUMENT = 2


class ArgumentProblem(Exception):
    """A command-line value that cannot be used; the message names the option."""


def progress_bar(label: str) -> Callable[[float], None] | None:
    """A one-line progress bar on stderr, only when stderr is a terminal."""
    if not sys.stderr.isatty():
        return None
    last = [0.0]

    def show(fraction: float) -> None:
        now = time.monotonic()
        if now - last[0] < 0.2 and fraction < 1.0:
            return
        last[0] = now
        n = int(30 * min(max(fraction, 0.0), 1.0))
        sys.stderr.write(f"\r{label} [{'#' * n}{'.' * (30 - n)}] {100 * fraction:5.1f}%")
        if fraction >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


def _load(run_arg: str) -> RunData:
    from offboard.records.reader import load_run

    p = Path(run_arg)
    if not p.exists():
        raise ArgumentProblem(f"RUN {run_arg!r}: no such run folder or tlog")
    try:
        return load_run(p, progress=progress_bar(f"reading {p.name}"))
    except FileNotFoundError as exc:
        raise ArgumentProblem(f"RUN {run_arg!r}: {exc}") from None


def _overrides(args: argparse.Namespace) -> list[dict[str, Any]]:
    from offboard.analysis.recorded_config import parse_assignment
    from offboard.core.config import load_toml

    out: list[dict[str, Any]] = []
    for path in args.config or []:
        if not Path(path).is_file():
            raise ArgumentProblem(f"--config {path!r}: no such file")
        try:
            out.append(load_toml(path))
        except ConfigError as exc:
            raise ArgumentProblem(f"--config {path!r}: {exc}") from None
        except Exception as exc:  # TOML syntax errors
            raise ArgumentProblem(f"--config {path!r}: not valid TOML: {exc}") from None
    for text in args.set or []:
        try:
            out.append(parse_assignment(text))
        except ConfigError as exc:
            raise ArgumentProblem(str(exc)) from None
    return out


def _scenario(args: argparse.Namespace) -> dict[str, Any] | None:
    """``--scenario NAME``: its tables, merged under the recorded config (for records without a scenario)."""
    name = getattr(args, "scenario", None)
    if not name:
        return None
    from offboard.core.config import load_toml, resolve_config

    try:
        return load_toml(resolve_config(name))
    except (ConfigError, FileNotFoundError, OSError) as exc:
        raise ArgumentProblem(f"--scenario {name!r}: {exc}") from None


def _default_out(run: RunData, name: str) -> Path:
    p = Path(run.path)
    return p / name if p.is_dir() else p.with_name(f"{p.stem}-{name}")


def cmd_replay(args: argparse.Namespace) -> int:
    from offboard.analysis.replay import replay
    from offboard.analysis.replay_result import format_diff, write_replay

    run = _load(args.run)
    overrides = _overrides(args)
    try:
        result = replay(run, overrides, estimator=args.estimator, base=_scenario(args), progress=progress_bar("replay"))
    except ConfigError as exc:
        opt = "--config/--set" if overrides else "the recorded config.json"
        raise ArgumentProblem(f"{opt}: {exc}") from None
    out = Path(args.out) if args.out else _default_out(run, "replay")
    paths = write_replay(result, out)
    summary = result.diff_summary()
    if args.json:
        print(json.dumps(json.loads(paths["diff"].read_text()), indent=2))
    else:
        print(format_diff(summary))
        print("wrote " + ", ".join(str(p) for p in paths.values()))
    if result.mode == "control" and not overrides and args.estimator in (None, "telemetry") and summary["different"]:
        return 1  # the same code and config should reproduce the run exactly
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from offboard.analysis.flightplots import plot_run

    run = _load(args.run)
    out = Path(args.out) if args.out else _default_out(run, "plots")
    try:
        paths = plot_run(run, out, base=_scenario(args))
    except ConfigError as exc:
        raise ArgumentProblem(f"--scenario or config.json: {exc}") from None
    for w in run.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from offboard.analysis.json_safe import json_safe
    from offboard.analysis.report import flight_report, format_report

    if not 0.0 < args.tolerance:
        raise ArgumentProblem(f"--tolerance {args.tolerance}: must be > 0 (metres)")
    run = _load(args.run)
    try:
        rep = flight_report(run, position_tolerance=args.tolerance, overrides=_overrides(args), base=_scenario(args))
    except ConfigError as exc:
        raise ArgumentProblem(f"--config/--set or config.json: {exc}") from None
    text = json.dumps(json_safe(rep), indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n", encoding="utf-8")
    print(text if args.json else format_report(rep))
    if args.out and not args.json:
        print(f"wrote {args.out}")
    return 0


def _guarded(fn: Callable[[argparse.Namespace], int], name: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        try:
            return fn(args)
        except ArgumentProblem as exc:
            print(f"offboard {name}: {exc}", file=sys.stderr)
            return EXIT_BAD_ARGUMENT

    run.__name__ = fn.__name__
    return run


def _scenario_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default=None, metavar="NAME",
                   help="scenario (configs/NAME.toml or a path) for a record whose config.json has none: its "
                        "[vehicle], [target], [setpoint], [gains] give the controller and the goal")  # fmt: skip


def _overrides_args(p: argparse.ArgumentParser) -> None:
    _scenario_arg(p)
    p.add_argument("--config", action="append", metavar="FILE.toml",
                   help="TOML merged over the recorded config.json, table by table (repeatable), e.g. a [gains] "
                        "or [estimator] table with the values to try")  # fmt: skip
    p.add_argument("--set", action="append", metavar="TABLE.KEY=VALUE",
                   help="one override, e.g. --set gains.k1=0.3 or --set app.rate_lead_time=[0.06,0.06,0.2] "
                        "(repeatable, applied after --config)")  # fmt: skip


def add_subcommands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``replay``, ``plot`` and ``report`` on an ``argparse`` sub-parsers object."""
    p = sub.add_parser(
        "replay",
        help="re-run a flight record's telemetry and features through the estimator/controller/setpoint code",
        description="Feed the recorded telemetry and feature results of RUN, in recorded order, through the app's "
        "telemetry parser, estimator, controller and setpoint encoding; write the re-computed setpoints beside the "
        "recorded ones (control_replayed.csv) and a diff summary (diff.json). With the recorded config every "
        "setpoint is reproduced bit for bit (exit 1 if not); with --config/--set the difference shows what the "
        "change would have commanded on the same inputs (open loop). A bare tlog replays the estimator alone "
        "and compares it with the autopilot's estimate (estimator_replayed.csv).",
    )
    p.add_argument("run", metavar="RUN", help="run folder (runs/...) or a .tlog file")
    _overrides_args(p)
    p.add_argument("--estimator", choices=("telemetry", "ekf"), default=None,
                   help="state estimate: the autopilot's telemetry as the app's default does, or the EKF "
                        "(default: telemetry for a run folder, ekf for a bare tlog)")  # fmt: skip
    p.add_argument("--out", default=None, help="output folder (default: RUN/replay, or TLOG-replay beside a tlog)")
    p.add_argument("--json", action="store_true", help="print the diff summary as JSON")
    p.set_defaults(func=_guarded(cmd_replay, "replay"))

    p = sub.add_parser(
        "plot",
        help="PNG figures of a flight record (paper layout, tracking errors, link and events)",
        description="Write flight.png (Fig. 7/9/10 layout: position, attitude, velocity, |delta1| and the Lyapunov "
        "function over the servo window), errors.png (tracking errors, features, thrust, phases) and link.png "
        "(message rates, sequence losses, latency, mission phases, vehicle mode and failsafe events).",
    )
    p.add_argument("run", metavar="RUN", help="run folder (runs/...) or a .tlog file")
    p.add_argument("--out", default=None, help="output folder (default: RUN/plots, or TLOG-plots beside a tlog)")
    _scenario_arg(p)
    p.set_defaults(func=_guarded(cmd_plot, "plot"))

    p = sub.add_parser(
        "report",
        help="convergence time, steady-state offsets, RMS errors, setpoint rate, link and failsafe events",
        description="Figures of merit of RUN from its records: convergence time of |delta1| (1 % and 10 %) and of "
        "the position, steady-state offsets and RMS tracking errors over the last third of the servo window, "
        "setpoint rate and gaps, packet losses and latency, failsafe/refusal events. Text, or JSON with --json.",
    )
    p.add_argument("run", metavar="RUN", help="run folder (runs/...) or a .tlog file")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--out", default=None, metavar="FILE.json", help="also write the JSON report to this file")
    p.add_argument("--tolerance", type=float, default=0.1,
                   help="position convergence tolerance, m (default 0.1)")  # fmt: skip
    _overrides_args(p)
    p.set_defaults(func=_guarded(cmd_report, "report"))


def main(argv: list[str] | None = None) -> int:
    """The analysis sub-commands alone: ``python -m offboard.cli.analysis replay RUN``."""
    parser = argparse.ArgumentParser(prog="offboard", description="Analysis of offboard flight records.")
    sub = parser.add_subparsers(dest="command", required=True)
    add_subcommands(sub)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"offboard: config error: {exc}", file=sys.stderr)
        return EXIT_BAD_ARGUMENT
    except KeyboardInterrupt:
        print("offboard: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""offboard.analysis.replay on a real app run (tests/flight_records.py: the app flies a whole mission against the
scripted vehicle on UDP loopback, wall clock, real IBVS controller) and on a bare tlog."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest

from offboard.analysis.recorded_config import parse_assignment
from offboard.analysis.replay import replay
from offboard.analysis.replay_result import write_replay
from offboard.core.config import ConfigError
from offboard.records.reader import load_run
from tests.flight_records import app_run


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return app_run(tmp_path_factory.mktemp("flight"))


@pytest.fixture(scope="module")
def run(flight):
    return load_run(flight[0])


@pytest.fixture(scope="module")
def same(run):
    return replay(run)


def test_replay_with_the_recorded_config_reproduces_every_setpoint_bit_for_bit(flight, run, same):
    _, summary = flight
    steps = same.steps
    assert len(steps) == summary.setpoints_sent > 200  # ~1450 on an idle machine, fewer under load
    assert all(s.replayed is not None for s in steps)
    bad = [s for s in steps if not s.identical]
    assert not bad, f"{len(bad)} setpoints differ, first: {bad[0]}"
    # every phase of the mission was replayed, and the servo steps ran the IBVS law on the features
    phases = {s.phase for s in steps}
    assert {"idle", "takeoff", "servo", "hover"} <= phases
    servo = [s for s in steps if s.phase == "servo"]
    assert sum(s.status == "servo" for s in servo) > 0.9 * len(servo)
    assert max(s.delta1_norm for s in servo) > 0.05 and np.isfinite([s.lyapunov for s in servo]).all()
    assert same.features_fed == summary.frames and same.hover_thrust == pytest.approx(0.42)
    assert len({s.recorded for s in servo}) > 0.5 * len(servo)  # the setpoints really vary
    d = same.diff_summary()
    assert d["identical"] == d["setpoints_recorded"] and d["different"] == 0
    assert d["max_abs_diff"] == [0.0, 0.0, 0.0, 0.0]


def test_a_changed_gain_changes_the_servo_setpoints_only(run, same):
    res = replay(run, [parse_assignment("gains.k1=0.3")])
    assert len(res.steps) == len(same.steps)
    by = res.diff_summary()["by_phase"]
    assert by["idle"]["identical"] == by["idle"]["steps"]
    assert by["takeoff"]["identical"] == by["takeoff"]["steps"]
    assert by["servo"]["identical"] < 0.05 * by["servo"]["steps"]
    diff = np.array([np.subtract(s.replayed, s.recorded) for s in res.steps if s.phase == "servo"])
    assert np.all(np.isfinite(diff)) and np.abs(diff).max() > 1e-3
    # the lead time of the rate loop changes the rates setpoints in servo, not the thrust
    res = replay(run, [{"app": {"rate_lead_time": [0.06, 0.06, 0.2]}}])
    servo = [s for s in res.steps if s.phase == "servo"]
    assert sum(not s.identical for s in servo) > 0.9 * len(servo)
    assert all(s.replayed[3] == s.recorded[3] for s in servo)


def test_the_recorded_features_matter(flight, tmp_path):
    """One feature result changed on disk: the setpoints after it differ, those before do not."""
    folder = tmp_path / "run"
    shutil.copytree(flight[0], folder, ignore=shutil.ignore_patterns("replay"))
    lines = (folder / "features.jsonl").read_text().splitlines()
    servo_t = [float(r["t"]) for r in csv.DictReader(open(folder / "control.csv")) if r["phase"] == "servo"]
    mid = 0.5 * (servo_t[0] + servo_t[-1])
    k = next(i for i, ln in enumerate(lines) if json.loads(ln)["t"] > mid and "h" in json.loads(ln))
    row = json.loads(lines[k])
    row["h"][0][1] += 0.01
    lines[k] = json.dumps(row)
    (folder / "features.jsonl").write_text("\n".join(lines) + "\n")
    res = replay(load_run(folder))
    t_wall = float(list(csv.DictReader(open(folder / "frames.csv")))[k]["t_wall"])
    before = [s for s in res.steps if s.t_wall < t_wall]
    after = [s for s in res.steps if s.t_wall > t_wall + 1e-3]
    assert before and all(s.identical for s in before)
    assert after and not after[0].identical and after[0].phase == "servo"


def test_settings_set_in_code_after_the_config_are_replayed_as_flown(flight, tmp_path):
    """A caller may change the settings after reading the config (offboard.cli.fly sets the output mode): the
    record's ``flown.settings`` is what flew, and wins over the config tables for those fields."""
    folder = tmp_path / "run"
    shutil.copytree(flight[0], folder, ignore=shutil.ignore_patterns("replay"))
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["flown"]["settings"]["setpoints"]["mode"] == "rates"
    cfg["app"]["output"] = "torque"  # as if set to rates in code after reading a config that says torque
    cfg["app"]["servo_duration"] = 9.0
    (folder / "config.json").write_text(json.dumps(cfg))
    res = replay(load_run(folder))
    assert len(res.steps) == flight[1].setpoints_sent and all(s.identical for s in res.steps)
    # an override of another field still applies on top
    res = replay(load_run(folder), [{"app": {"rate_lead_time": [0.06, 0.06, 0.2]}}])
    assert sum(not s.identical for s in res.steps if s.phase == "servo") > 0


def test_write_replay_files(run, same, tmp_path):
    paths = write_replay(same, tmp_path / "replay")
    rows = list(csv.DictReader(open(paths["control"])))
    assert len(rows) == len(same.steps) and all(r["identical"] == "1" for r in rows)
    assert float(rows[-1]["rec_3"]) == same.steps[-1].recorded[3]  # repr round-trips the float32 value
    diff = json.loads(paths["diff"].read_text())
    assert diff["identical"] == len(rows) and diff["tlog"]["bad_spans"] == []


def test_a_truncated_tlog_replays_up_to_the_cut(flight, tmp_path):
    folder = tmp_path / "cut"
    shutil.copytree(flight[0], folder, ignore=shutil.ignore_patterns("replay"))
    tlog = folder / "flight.tlog"
    data = tlog.read_bytes()
    full = load_run(flight[0]).records
    cut = full[int(len(full) * 0.6)].offset + 5  # SIGKILL mid-record
    tlog.write_bytes(data[:cut])
    run = load_run(folder)
    assert [(s.kind, s.start, s.end) for s in run.tlog_stats.bad_spans] == [("truncated", cut - 5, cut)]
    assert any("truncated" in w for w in run.warnings)
    res = replay(run)
    kept = [r for r in full if r.link == 1 and r.type == "SET_ATTITUDE_TARGET" and r.offset + 8 + len(r.raw) <= cut]
    assert 0 < len(res.steps) == len(kept) < flight[1].setpoints_sent
    assert all(s.identical for s in res.steps)


def test_a_bare_tlog_replays_the_estimator_alone(flight, tmp_path):
    bare = tmp_path / "bare.tlog"
    shutil.copyfile(flight[0] / "flight.tlog", bare)
    res = replay(load_run(bare))
    assert res.mode == "estimator" and res.estimator == "ekf" and not res.steps
    d = res.diff_summary()["estimator_vs_autopilot"]
    assert d["points"] > 100
    # while the scripted vehicle flies by its dynamics (not the kinematic AUTO.LAND descent), the EKF on its
    # IMU + attitude + velocity telemetry agrees with the vehicle's own attitude and velocity
    servo_end = max(float(r["t"]) for r in csv.DictReader(open(flight[0] / "control.csv")) if r["phase"] == "servo")
    pts = [p for p in res.estimator_points if 0.5 < p.t < servo_end and np.all(np.isfinite(p.reference))]
    err = np.array([np.subtract(p.estimate, p.reference) for p in pts])
    assert len(pts) > 100
    assert np.degrees(np.sqrt(np.mean(err[:, :2] ** 2))) < 0.05  # roll, pitch
    assert np.sqrt(np.mean(err[:, 3:] ** 2)) < 0.02  # m/s
    paths = write_replay(res, tmp_path / "out")
    assert "estimator" in paths and "control" not in paths
    # a worse filter setting shows: a 30x larger velocity noise trusts the IMU integration more
    res2 = replay(load_run(bare), [{"estimator": {"velocity_noise": 1.5}}])
    assert res2.diff_summary()["estimator_vs_autopilot"] != d


def test_bad_overrides_name_the_field(run):
    with pytest.raises(ConfigError, match="gains"):
        replay(run, [{"gains": {"k1": 2.0}}])  # violates Lemma 3.3
    with pytest.raises(ConfigError, match="app: unknown field"):
        replay(run, [{"app": {"bogus": 1}}])
    with pytest.raises(ConfigError, match=r"TABLE\.KEY=VALUE"):
        parse_assignment("k1")


def test_cli_replay_report_plot(flight, tmp_path, capsys):
    import argparse

    from offboard.cli.analysis import add_subcommands

    parser = argparse.ArgumentParser(prog="offboard")
    add_subcommands(parser.add_subparsers(dest="command", required=True))

    def run_cli(*argv):
        args = parser.parse_args([str(a) for a in argv])
        return args.func(args)

    folder = flight[0]
    assert run_cli("replay", folder, "--out", tmp_path / "same", "--json") == 0
    diff = json.loads(capsys.readouterr().out)
    assert diff["different"] == 0 and diff["identical"] == flight[1].setpoints_sent
    over = tmp_path / "gains.toml"
    over.write_text("[gains]\nk1 = 0.3\n")
    assert run_cli("replay", folder, "--config", over, "--out", tmp_path / "k1") == 0
    assert "different" in capsys.readouterr().out
    rows = list(csv.DictReader(open(tmp_path / "k1" / "control_replayed.csv")))
    assert any(r["identical"] == "0" for r in rows)
    # errors name the option, exit status 2
    assert run_cli("replay", tmp_path / "nope") == 2
    assert "RUN" in capsys.readouterr().err
    assert run_cli("replay", folder, "--config", tmp_path / "missing.toml") == 2
    assert "--config" in capsys.readouterr().err
    assert run_cli("replay", folder, "--set", "gains.k1=2.0") == 2
    assert "Lemma 3.3" in capsys.readouterr().err
    assert run_cli("report", folder, "--tolerance", "-1") == 2
    assert "--tolerance" in capsys.readouterr().err
    assert run_cli("report", folder, "--out", tmp_path / "r.json") == 0
    assert "setpoints:" in capsys.readouterr().out
    assert json.loads((tmp_path / "r.json").read_text())["setpoints"]["count"] == flight[1].setpoints_sent
    with pytest.raises(SystemExit):
        parser.parse_args(["replay", str(folder), "--estimator", "kalman"])
    assert "--estimator" in capsys.readouterr().err


def test_torque_output_on_the_vehicle_clock_is_reproduced_too(tmp_path_factory):
    folder, summary = app_run(tmp_path_factory.mktemp("torque"), "torque")
    run = load_run(folder)
    res = replay(run)
    assert {r.type for r in run.records if r.link == 1} >= {"SET_ACTUATOR_CONTROL_TARGET"}
    assert len(res.steps) == summary.setpoints_sent > 100
    assert all(s.identical for s in res.steps)
    assert {"takeoff", "servo"} <= {s.phase for s in res.steps}
    changed = replay(run, [{"gains": {"k3": 4.0}}])
    servo = [s for s in changed.steps if s.phase == "servo"]
    assert sum(not s.identical for s in servo) > 0.9 * len(servo)


def test_an_app_flight_with_the_ekf_in_the_loop_is_reproduced_with_the_ekf(tmp_path_factory):
    folder, summary = app_run(tmp_path_factory.mktemp("ekf"), "ekf")
    run = load_run(folder)
    res = replay(run, estimator="ekf")
    assert len(res.steps) == summary.setpoints_sent and all(s.identical for s in res.steps)
    # the record says which estimator flew (and its config): no --estimator needed
    assert run.config["flown"]["estimator"]["kind"] == "ekf"
    recorded = replay(run)
    assert recorded.estimator == "ekf" and all(s.identical for s in recorded.steps)
    assert res.counters["ekf_imu"] > 300 and res.counters["ekf_attitude"] > 300
    # the pass-through estimate is not what flew: the servo setpoints differ
    other = replay(run, estimator="telemetry")
    servo = [s for s in other.steps if s.phase == "servo"]
    assert sum(not s.identical for s in servo) > 0.5 * len(servo)
    # and a filter setting changes them
    noisy = replay(run, [{"estimator": {"attitude_noise": 0.05}}], estimator="ekf")
    assert sum(not s.identical for s in noisy.steps if s.phase == "servo") > 0.5 * len(servo)


def test_a_flight_of_the_rates_law_is_reproduced_and_its_gains_replayed(tmp_path_factory):
    """The rates-level law (app.law = "rates", with its integral action, the hold's height integral and the hand-over
    blend): the record names its class, every setpoint is reproduced, a [rates_gains] override changes the servo
    setpoints only, and the torque law's lead time changes none (the law and the hold give their own rates)."""
    folder, summary = app_run(tmp_path_factory.mktemp("rates_law"), "rates_law")
    run = load_run(folder)
    flown = run.config["flown"]
    assert flown["controller"]["class"] == "offboard.core.rates_law.RatesController"
    assert flown["controller"]["gains"]["ki_image"] == 0.02 and flown["settings"]["law"] == "rates"
    res = replay(run)
    assert len(res.steps) == summary.setpoints_sent > 200
    bad = [s for s in res.steps if not s.identical]
    assert not bad, f"{len(bad)} setpoints differ, first: {bad[0]}"
    servo = [s for s in res.steps if s.phase == "servo"]
    assert sum(s.status == "servo" for s in servo) > 0.9 * len(servo)
    assert max(s.delta1_norm for s in servo) > 0.01 and np.isfinite([s.lyapunov for s in servo]).all()
    by = replay(run, [parse_assignment("rates_gains.ki_speed=0.5")]).diff_summary()["by_phase"]
    assert by["takeoff"]["identical"] == by["takeoff"]["steps"] and by["idle"]["identical"] == by["idle"]["steps"]
    assert by["servo"]["identical"] < 0.1 * by["servo"]["steps"]
    lead = replay(run, [{"app": {"rate_lead_time": [0.06, 0.06, 0.2]}}])
    assert all(s.identical for s in lead.steps)
    with pytest.raises(ConfigError, match="ki_speed"):
        replay(run, [parse_assignment("rates_gains.ki_speed=2.5")])  # beyond the forward channel's bound


def test_a_lockstep_flight_against_the_built_in_sim_is_reproduced(tmp_path_factory, tmp_path, capsys):
    from offboard.cli.analysis import main
    from tests.flight_records import sim_run

    folder, summary = sim_run(tmp_path_factory.mktemp("sim"))
    run = load_run(folder)
    assert "setpoints" in run.config and "gains" not in run.config  # a dump of AppSettings, no scenario
    # the app recorded the controller it was given (class and parameters) and its estimator: every setpoint is
    # reproduced from the record alone
    flown = run.config["flown"]
    assert flown["controller"]["class"] == "offboard.core.control.IbvsController" and flown["scenario"] is None
    assert flown["estimator"]["kind"] == "telemetry"
    res = replay(run)
    servo = [s for s in res.steps if s.phase == "servo"]
    assert servo and len(res.steps) == summary.setpoints_sent and all(s.identical for s in res.steps)
    # the sim starts in the air, armed: the hover before take-off holds where the mission said (an event)
    assert "hover" in {s.phase for s in res.steps} and res.counters["hold_positions_guessed"] == 0
    # a record without it (made before the app recorded what flew): without a scenario the servo steps cannot
    # be re-computed, and say so; the other phases still are
    old = tmp_path / "old"
    shutil.copytree(folder, old)
    cfg = json.loads((old / "config.json").read_text())
    del cfg["flown"]
    (old / "config.json").write_text(json.dumps(cfg))
    res = replay(load_run(old))
    servo = [s for s in res.steps if s.phase == "servo"]
    assert servo and all(s.replayed is None for s in servo) and any("no scenario" in w for w in res.warnings)
    assert all(s.identical for s in res.steps if s.phase != "servo")
    # with the scenario it flew (--scenario), every setpoint is reproduced
    assert main(["replay", str(old), "--scenario", "paper_ideal", "--out", str(tmp_path / "o"), "--json"]) == 0
    diff = json.loads(capsys.readouterr().out)
    assert diff["identical"] == summary.setpoints_sent and diff["by_phase"]["servo"]["identical"] == len(servo)
    assert main(["replay", str(folder), "--scenario", "paper_ideal", "--out", str(tmp_path), "--json"]) == 0
    diff = json.loads(capsys.readouterr().out)
    assert diff["identical"] == summary.setpoints_sent and diff["by_phase"]["servo"]["identical"] == len(servo)
    assert main(["report", str(folder), "--scenario", "paper_ideal", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["servo"]["delta1_final"] < rep["servo"]["delta1_initial"]
    assert rep["setpoints"]["rate_vehicle_hz"] == pytest.approx(250.0, rel=0.05)  # lockstep: one per sim step

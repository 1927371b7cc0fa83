import csv
import json
import subprocess
import sys

import pytest

REQUIRED = ["t", "x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "delta1_norm", "lyapunov", "thrust"]


def offboard(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "offboard.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


def test_simulate_writes_trajectory_summary_and_figure(tmp_path):
    out = tmp_path / "run"
    res = offboard("simulate", "--scenario", "paper_perturbed", "--duration", "3", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "scenario paper_perturbed" in res.stdout and "drag analysis" in res.stdout
    with open(out / "trajectory.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0][: len(REQUIRED)] == REQUIRED
    assert len(rows) == 1 + 3 * 50 + 1  # 50 Hz log, both ends
    summary = json.loads((out / "summary.json").read_text())
    for key in ("convergence_time_s", "final_state", "steady_state_mean", "rotor_thrust_min_N",
                "rotor_thrust_max_N", "lyapunov_monotone", "steady_state_analysis"):
        assert key in summary
    assert (out / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_region_prints_the_68_estimate(tmp_path):
    res = offboard("region", "--scenario", "paper_ideal", "--out", str(tmp_path / "fig6.png"), "--resolution", "61")
    assert res.returncode == 0, res.stderr
    assert "h_max = 5.762 m" in res.stdout
    assert (tmp_path / "fig6.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["simulate", "--scenario", "nope"], "scenario 'nope' not found"),
        (["simulate"], "--scenario"),
        (["simulate", "--scenario", "paper_ideal", "--duration", "x"], "--duration: 'x': must be a finite number > 0"),
        (["fly", "--lockstep-lead", "2"], "--lockstep-lead: invalid choice: 2"),
        (["fly", "--cpus", "all"], "--cpus: invalid choice: 'all'"),
    ],
)
def test_errors_name_the_bad_option(args, message):
    res = offboard(*args)
    assert res.returncode == 2
    assert message in res.stderr


def _simulator_kwargs(monkeypatch, tmp_path, argv) -> dict:
    """What `offboard fly ARGV` asks of offboard.cli.fly.SimulatorProcess (no process is started)."""
    import offboard.cli.fly as fly_module
    from offboard.cli.main import main

    seen = {}

    class Started(Exception):
        pass

    class Simulator:  # records what fly() asks for instead of starting a process
        def __init__(self, scenario, **kwargs):
            seen.update(kwargs)
            raise Started

    monkeypatch.setattr(fly_module, "SimulatorProcess", Simulator)
    with pytest.raises(Started):
        main(["fly", *argv, "--api-port", "0", "--out", str(tmp_path), "--quiet"])
    return seen


@pytest.mark.parametrize(("argv", "lead"), [([], 1), (["--lockstep-lead", "0"], 0), (["--lockstep-lead", "1"], 1)])
def test_fly_hands_its_lockstep_lead_to_the_simulator(monkeypatch, tmp_path, argv, lead):
    """`offboard fly --lockstep-lead N` (default offboard.cli.fly.FLY_LOCKSTEP_LEAD) starts the sim with that lead."""
    seen = _simulator_kwargs(monkeypatch, tmp_path, argv)
    assert seen["lockstep_lead"] == lead and seen["lockstep"] is True


@pytest.mark.parametrize(("argv", "apart"), [([], True), (["--cpus", "shared"], False), (["--cpus", "apart"], True),
                                             (["--speed", "2"], False)])
def test_fly_pins_sim_and_app_apart_in_lockstep_unless_told_not_to(monkeypatch, tmp_path, argv, apart):
    """`offboard fly` pins the lockstep sim and the app to separate CPUs by default; `--cpus shared` and real time
    (`--speed`) leave them to the scheduler."""
    assert _simulator_kwargs(monkeypatch, tmp_path, argv)["cpus_apart"] is apart


def test_every_subcommand_answers_help():
    """Each sub-command the top-level help lists prints its own help (`offboard sim -h` once failed on 3.11)."""
    listed = offboard("--help").stdout.split("{", 1)[1].split("}", 1)[0].split(",")
    assert "sim" in listed and "fly" in listed
    for name in listed:
        res = offboard(name, "--help")
        assert res.returncode == 0 and f"usage: offboard {name}" in res.stdout, (name, res.stderr)


def test_sim_takes_the_simulators_options():
    """`offboard sim --speed 1 ...` reaches the simulator's parser: it starts on ephemeral ports and stops."""
    ports = "api=0,api_local=0,gcs=0,gcs_local=0,truth=0,camera=0"
    res = offboard("sim", "--speed", "1", "--duration", "0.2", "--camera", "off", "--ports", ports)
    assert res.returncode == 0, res.stderr
    assert '"ready": true' in res.stdout and '"speed": 1.0' in res.stdout
    bad = offboard("sim", "--speed", "0", "--ports", ports)
    assert bad.returncode == 2 and "--speed must be > 0" in bad.stderr


RUN = ["run", "--connect", "udpin:127.0.0.1:0", "--camera", "sim:1"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["run", "--connect", "bogus://x", "--camera", "sim:1"], "connection string 'bogus://x'"),
        (["run", "--connect", "udpin:192.0.2.1:14540", "--camera", "sim:1"], "set loopback_only = false"),
        (["run", "--connect", "udpin:127.0.0.1:99999", "--camera", "sim:1"], "port 99999 out of range"),
        (["run", "--connect", "udpin:127.0.0.1:abc", "--camera", "sim:1"], "port 'abc' is not a number"),
        (["run", "--connect", "udpin:127.0.0.1:0", "--camera", "sim:notaport"], "expected sim:PORT"),
        (["run", "--connect", "udpin:127.0.0.1:0", "--camera", "no/such/video.mp4"], "no such video file"),
        ([*RUN, "--config", "nosuch.toml"], "link config 'nosuch.toml' not found"),
        ([*RUN, "--camera-latency", "-1"], "argument --camera-latency: '-1': must be a finite number >= 0"),
        (["fly", "--speed", "nan"], "argument --speed: 'nan': must be a finite number > 0"),
        (["fly", "--speed", "0"], "argument --speed: '0': must be a finite number > 0"),
        (["fly", "--duration", "-5"], "argument --duration: '-5': must be a finite number > 0"),
        (["fly", "--api-port", "99999"], "argument --api-port: '99999': must be a port number"),
        (["fly", "--scenario", "nosuch"], "scenario 'nosuch' not found"),
    ],
)
def test_user_errors_exit_2_with_one_line_and_no_run_folder(tmp_path, args, message):
    res = offboard(*args, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert message in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "runs").exists() or not any(p.is_dir() for p in (tmp_path / "runs").iterdir())

"""`offboard fly`'s pieces in lockstep with pixels and the EKF, twice: every frame the sim renders is extracted
and used (none lost, no frame wait timed out), the sim runs in lockstep from the first marker to the end
(no lockstep timeout), and the two runs send the same setpoints, value for value."""

from __future__ import annotations

import asyncio
import csv
import dataclasses
from pathlib import Path

import pytest

from offboard.app.app import run_app
from offboard.cli.fly import (
    HOST,
    SimulatorProcess,
    _controller,
    app_settings,
    free_udp_port,
    make_estimator,
    pixel_feature_source,
)
from offboard.core.scenario import load_scenario
from offboard.records.writer import LINK_OUT
from tests.mavlogdump import read_tlog

SERVO = 2.0  # s of sim time


def fly_once(folder: Path, lead: int, scenario: str = "paper_ideal_pixels"):
    folder.mkdir()
    sc = load_scenario(scenario)
    port = free_udp_port()
    # long timeouts: on a loaded machine a slow step must wait, not change the run
    sim = SimulatorProcess(str(sc.path), lockstep=True, sensors="model", api_port=port, gcs_port=free_udp_port(),
                           truth_port=free_udp_port(), log_path=folder / "sim.log", lockstep_timeout=30.0,
                           lockstep_lead=lead)
    settings = app_settings(sc, f"udpin:{HOST}:{port}", "rates", "lockstep", SERVO, folder, status=False,
                            handle_signals=False, wall_timeout=240.0, frame_wait_timeout=20.0)
    settings = dataclasses.replace(settings, mission=dataclasses.replace(settings.mission, on_stop="loiter"))
    assert settings.frame_latency == sc.raw["camera"].get("exposure_latency_s", 0.0)
    with sim:
        summary = asyncio.run(run_app(settings, controller=_controller(sc, settings),
                                      feature_source=pixel_feature_source(sc, sim.info["ports"]["camera"]),
                                      estimator=make_estimator("ekf", sc)))
    log = (folder / "sim.log").read_text()
    return summary, Path(summary.run_dir), log


def setpoints(run_dir: Path) -> list[tuple]:
    out = []
    for _, link, m in read_tlog(run_dir / "flight.tlog"):
        if link == LINK_OUT and m.get_type() == "SET_ATTITUDE_TARGET":
            d = m.to_dict()
            out.append((d["time_boot_ms"], d["type_mask"], tuple(d["q"]), d["body_roll_rate"], d["body_pitch_rate"],
                        d["body_yaw_rate"], d["thrust"]))
    return out


def answers(run_dir: Path) -> list[tuple[str, int]]:
    """(type, time_boot_ms) of every answer to a marker the app sent: setpoints and SYSTEM_TIME echoes."""
    return [(m.get_type(), m.time_boot_ms) for _, link, m in read_tlog(run_dir / "flight.tlog")
            if link == LINK_OUT and m.get_type() in ("SET_ATTITUDE_TARGET", "SYSTEM_TIME")]


def frames(run_dir: Path) -> list[tuple[str, str, str]]:
    with open(run_dir / "frames.csv", newline="") as fh:
        return [(r["t"], r["seq"], r["status"]) for r in csv.DictReader(fh)]


@pytest.mark.parametrize(("lead", "scenario"), [(0, "paper_ideal_pixels"), (1, "paper_ideal_pixels"),
                                                (1, "paper_ideal_pixels_latency")])
def test_two_lockstep_pixel_runs_send_the_same_setpoints(tmp_path, lead, scenario):
    """With ``lead`` 1 the sim runs the next block while the app answers the last marker (docs/sim.md); with a
    camera latency the frames are extracted while both go on."""
    runs = [fly_once(tmp_path / name, lead, scenario) for name in ("a", "b")]
    for summary, run_dir, sim_log in runs:
        assert summary.outcome == "completed", summary
        assert "servo" in [d for _, d, _ in summary.transitions]
        # every frame the sim announced was extracted and used: consecutive frame numbers, nothing timed out -
        # but those not due by the last answer (rendered in the block the sim ran ahead, or within the camera's
        # latency of the end)
        seqs = [int(s) for _, s, _ in frames(run_dir)]
        assert summary.frames == len(seqs) > 25 * SERVO
        assert summary.frames + summary.frames_not_due == summary.frame_triggers and summary.frames_not_due <= 2
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and summary.frame_wait_timeouts == 0
        assert "running on in real time" not in sim_log  # every marker was answered in time
        ans = answers(run_dir)
        assert [t for _, t in ans] == [4 * k for k in range(len(ans))]  # one answer per 4 ms block, from t = 0
        kinds = [k for k, _ in ans]  # echoes before streaming starts, then setpoints only (until the end)
        first = kinds.index("SET_ATTITUDE_TARGET")
        assert first > 0 and set(kinds[:first]) == {"SYSTEM_TIME"}
        assert kinds[first:first + 250 * int(SERVO + 1.0)] == ["SET_ATTITUDE_TARGET"] * (250 * int(SERVO + 1.0))
    (_, dir_a, _), (_, dir_b, _) = runs
    assert frames(dir_a) == frames(dir_b)
    assert (dir_a / "features.jsonl").read_text() == (dir_b / "features.jsonl").read_text()
    sp_a, sp_b = setpoints(dir_a), setpoints(dir_b)
    assert len(sp_a) > 250 * (SERVO + 1.0) and sp_a == sp_b

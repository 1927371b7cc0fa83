"""`offboard fly` in lockstep pins the simulator and the app to separate CPUs (offboard.cli.fly.pin_apart), on the
real simulator process, and gives the app's thread its CPUs back when the sim stops."""

import os

import pytest

from offboard.cli.fly import SimulatorProcess, free_udp_port, split_cpus

pinnable = pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                              reason="needs Linux CPU affinity and at least two CPUs")


def test_the_sim_gets_the_lowest_cpu_and_the_app_the_others():
    assert split_cpus({0, 1}) == ({0}, {1})
    assert split_cpus({7, 3, 5}) == ({3}, {5, 7})
    assert split_cpus({2}) is None
    assert split_cpus(set()) is None


def _thread_cpus(pid: int) -> dict[int, set[int]]:
    return {int(tid): os.sched_getaffinity(int(tid)) for tid in os.listdir(f"/proc/{pid}/task")}


@pinnable
@pytest.mark.parametrize("apart", [True, False])
def test_every_sim_thread_and_the_app_thread_are_pinned_apart_while_the_sim_runs(tmp_path, apart):
    own = os.sched_getaffinity(0)
    sim_cpus, app_cpus = split_cpus(own)
    sim = SimulatorProcess("paper_ideal_pixels", lockstep=True, api_port=free_udp_port(), gcs_port=free_udp_port(),
                           truth_port=free_udp_port(), log_path=tmp_path / "sim.log", cpus_apart=apart)
    try:
        with sim:
            threads = _thread_cpus(sim.proc.pid)
            assert len(threads) >= 1
            if apart:
                assert sim.cpus_before == own
                assert all(cpus == sim_cpus for cpus in threads.values()), threads
                assert os.sched_getaffinity(0) == app_cpus
            else:
                assert sim.cpus_before is None
                assert all(cpus == own for cpus in threads.values()), threads
                assert os.sched_getaffinity(0) == own
        assert os.sched_getaffinity(0) == own  # handed back when the sim stops
    finally:
        os.sched_setaffinity(0, own)  # never leave the test process pinned, whatever failed

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.core.config import ConfigError, Fields
from offboard.core.geometry import quat_to_rot
from offboard.core.vehicle import Perturbations, PlantState, VehicleParams, drag_force, torque_surge
from sim_bridge.plant import X4Plant
from tests.reference import assert_within_reference

INERTIA_DIAG = [0.4, 0.4, 0.6]
PAPER = {"mass": 0.6, "inertia_diag": INERTIA_DIAG, "gravity": 10.0, "arm": 0.25, "kappa": 0.01}


def params(**over: object) -> VehicleParams:
    return VehicleParams.from_fields(Fields({**PAPER, **over}, "vehicle"))


def hover_state() -> PlantState:
    return PlantState(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))


def test_hover_is_an_equilibrium() -> None:
    plant = X4Plant(params())
    s = plant.advance(hover_state(), 0.01, 100, 6.0, np.zeros(3))
    np.testing.assert_allclose(s.position, 0, atol=1e-12)
    np.testing.assert_allclose(s.velocity, 0, atol=1e-12)


def test_free_fall_and_thrust_direction() -> None:
    plant = X4Plant(params())
    s = plant.advance(hover_state(), 0.001, 1000, 0.0, np.zeros(3))
    assert s.position[2] == pytest.approx(0.5 * 10.0 * 1.0**2, rel=1e-9)  # falls down (+z NED)
    s = plant.advance(hover_state(), 0.001, 1000, 12.0, np.zeros(3))
    assert s.position[2] == pytest.approx(-0.5 * 10.0, rel=1e-9)  # 2 g of thrust climbs at g


def test_rk4_is_fourth_order() -> None:
    plant = X4Plant(params())
    s0 = PlantState(np.zeros(3), np.array([1.0, 0.5, -0.2]), np.array([1.0, 0, 0, 0]), np.array([0.3, -0.5, 1.0]))
    torque = np.array([0.05, -0.02, 0.03])
    ref = plant.advance(s0, 1e-4, 20000, 5.0, torque).as_vector()
    errs = [np.linalg.norm(plant.advance(s0, dt, int(round(2.0 / dt)), 5.0, torque).as_vector() - ref)
            for dt in (0.04, 0.02)]
    assert 12 < errs[0] / errs[1] < 20  # 2^4 = 16


def test_rotation_stays_orthonormal_over_a_million_steps() -> None:
    """The plant's fixed-step scheme over 10^6 steps of a tumbling, yawing airframe."""
    plant = X4Plant(params())
    s = PlantState(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.array([2.0, -1.0, 3.0]))
    s = plant.advance(s, 1e-3, 1_000_000, 6.0, np.array([0.01, -0.02, 0.005]))
    r = quat_to_rot(s.quaternion)
    assert np.max(np.abs(r @ r.T - np.eye(3))) < 1e-9
    assert abs(np.linalg.det(r) - 1.0) < 1e-9
    assert np.all(np.isfinite(s.omega))


def test_euler_equation_energy_conserved_without_torque() -> None:
    plant = X4Plant(params())
    w0 = np.array([0.5, 1.0, -0.7])
    s0 = PlantState(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), w0)
    s = plant.advance(s0, 1e-3, 5000, 6.0, np.zeros(3))
    inertia = np.diag(INERTIA_DIAG)
    assert s.omega @ inertia @ s.omega == pytest.approx(w0 @ inertia @ w0, rel=1e-9)
    assert np.linalg.norm(inertia @ s.omega) == pytest.approx(np.linalg.norm(inertia @ w0), rel=1e-9)


def test_drag_72_and_surge_71() -> None:
    np.testing.assert_allclose(drag_force(np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.3, 0.5])),
                               [-0.3, 1.2, -0.125])
    t = 7.0
    expected = 0.05 * np.array([0, 0.1 * np.cos(t / 10) * np.sin(t / 5), np.cos(t / 5) * np.sin(t / 10)])
    np.testing.assert_allclose(torque_surge(t, 0.05), expected)
    drag = X4Plant(params(), Perturbations(drag=np.array([0.3, 0.3, 0.5])))
    s = PlantState(np.zeros(3), np.array([2.0, 0, 0]), np.array([1.0, 0, 0, 0]), np.zeros(3))
    assert drag.derivative(0.0, s.as_vector(), 6.0, np.zeros(3))[3] == pytest.approx(-0.3 * 4 / 0.6)
    surge = X4Plant(params(), Perturbations(torque_surge_amplitude=0.05))
    np.testing.assert_allclose(surge.derivative(t, hover_state().as_vector(), 6.0, np.zeros(3))[10:13],
                               torque_surge(t, 0.05), atol=1e-15)


def test_derivative_is_the_rigid_body_equations() -> None:
    """The derivative against (1), (2) and (4) restated with numpy."""
    plant = X4Plant(params())
    rng = np.random.default_rng(3)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    x = np.concatenate((rng.normal(size=3), rng.normal(size=3), q, rng.normal(size=3)))
    thrust, torque = 5.5, rng.normal(size=3)
    d = plant.derivative(0.0, x, thrust, torque)
    r, v, w = quat_to_rot(q), x[3:6], x[10:13]
    inertia = np.diag(INERTIA_DIAG)
    np.testing.assert_allclose(d[0:3], r @ v, atol=1e-12)
    np.testing.assert_allclose(d[3:6], -np.cross(w, v) + (-thrust * np.array([0, 0, 1]) + 6.0 * r.T @ [0, 0, 1]) / 0.6,
                               atol=1e-12)
    np.testing.assert_allclose(d[10:13], np.linalg.solve(inertia, -np.cross(w, inertia @ w) + torque), atol=1e-12)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("mass", -1.0, "vehicle.mass = -1.0: must be > 0"),
        ("inertia_diag", [0.4, 0.4], "vehicle.inertia_diag"),
        ("rotor_thrust_max", 1.0, "cannot lift"),
        ("kappa", "x", "vehicle.kappa = 'x': must be a number"),
    ],
)
def test_bad_vehicle_config_names_the_field(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        params(**{field: value})


def test_unknown_vehicle_field_refused() -> None:
    with pytest.raises(ConfigError, match=r"unknown field.*mas"):
        VehicleParams.from_fields(Fields({**PAPER, "mas": 1.0}, "vehicle"))


# -- the plant against a recorded reference trajectory ----------------------------------------------------
# The plant is the reference shared by the MAVLink sim and the in-process runner. tests/data/plant_reference.npz
# holds 500 RK4 steps of a drag-on, tumbling airframe (every 5th state; no surge, whose sin/cos would bring in
# the platform's libm). The order of a sum's terms moves the last bits, a changed equation far more: the states
# must stay within PLANT_REL_TOL of each component's largest magnitude. When the plant is meant to change,
# re-record with
#     PYTHONPATH=$PWD python3 -c "from tests.test_plant import record_plant_reference; record_plant_reference()"
PLANT_REFERENCE = Path(__file__).resolve().parent / "data" / "plant_reference.npz"
PLANT_EVERY = 5
PLANT_REL_TOL = 1e-12


def plant_trajectory() -> np.ndarray:
    """Every ``PLANT_EVERY``-th state vector of 500 steps of 2 ms with a varying wrench, drag on."""
    plant = X4Plant(params(), Perturbations(np.array([0.3, 0.3, 0.5]), None))
    s = PlantState(np.array([5.0, 2.5, -4.0]), np.array([0.4, -0.1, 0.2]), np.array([0.9, 0.1, -0.2, 0.3]),
                   np.array([0.1, -0.2, 0.05]))  # fmt: skip
    kept = []
    for k in range(500):
        s = plant.step_wrench(s, 0.002, 6.0 + 0.001 * (k % 7), np.array([0.01, -0.02, 0.0001 * (k % 5)]))
        if k % PLANT_EVERY == PLANT_EVERY - 1:
            kept.append(s.as_vector())
    return np.array(kept)


def record_plant_reference(path: Path = PLANT_REFERENCE) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, states=plant_trajectory())


def test_plant_follows_the_recorded_trajectory() -> None:
    with np.load(PLANT_REFERENCE) as ref:
        expected = ref["states"]
    actual = plant_trajectory()
    assert_within_reference(actual, expected, PLANT_REL_TOL, "plant states")
    assert not np.allclose(actual[-1], actual[0])  # the airframe moved: the comparison is not between constants


# -- the compiled code is cached ---------------------------------------------------------------------------
ROOT = Path(__file__).resolve().parents[1]
BUILD_A_PLANT = (
    "from offboard.core.scenario import load_scenario\n"
    "from sim_bridge.plant import X4Plant, rk4_advance\n"
    "sc = load_scenario('paper_perturbed')\n"
    "X4Plant(sc.vehicle, sc.perturbations)\n"
    "print(sum(rk4_advance.stats.cache_hits.values()), sum(rk4_advance.stats.cache_misses.values()))\n"
)


def test_building_a_plant_loads_its_machine_code_and_a_second_process_compiles_nothing() -> None:
    """The RK4 loop is compiled when the plant is built (not at a flight's first step), and written to the cache
    beside the source: the next process (the sim is started as ``python -m sim_bridge`` by many tests) loads it."""
    runs = [subprocess.run([sys.executable, "-c", BUILD_A_PLANT], capture_output=True, text=True, cwd=ROOT,
                           timeout=600) for _ in range(2)]  # fmt: skip
    assert all(r.returncode == 0 for r in runs), [r.stderr for r in runs]
    assert sum(int(n) for n in runs[0].stdout.split()) == 1  # loaded or compiled while the plant was built
    assert runs[1].stdout.split() == ["1", "0"]  # one cache hit, no compilation


CALLEE = "from offboard.core.compiled import compiled\n\n\n@compiled\ndef gain(x: float) -> float:\n    return {} * x\n"
CALLER = (
    "from offboard.core.compiled import compiled\nfrom callee import gain\n\n\n"
    "@compiled\ndef twice(x: float) -> float:\n    return 2.0 * gain(x)\n"
)
RUN_CALLER = (
    "from caller import twice\n"
    "print(twice(1.0), sum(twice.stats.cache_hits.values()), sum(twice.stats.cache_misses.values()))\n"
)


def test_a_change_in_a_callees_file_recompiles_its_cached_callers(tmp_path: Path) -> None:
    """numba checks a cached function against its own file only; ``compiled`` adds its callees' stamps, so the
    plant's cached RK4 cannot keep an old ``quat_to_rot`` after a change of geometry.py."""
    (tmp_path / "caller.py").write_text(CALLER)
    env_path = {"PYTHONPATH": str(ROOT)}

    def run() -> list[str]:
        out = subprocess.run([sys.executable, "-c", RUN_CALLER], capture_output=True, text=True, cwd=tmp_path,
                             timeout=600, env={**os.environ, **env_path})  # fmt: skip
        assert out.returncode == 0, out.stderr
        return out.stdout.split()

    (tmp_path / "callee.py").write_text(CALLEE.format("3.0"))
    assert run() == ["6.0", "0", "1"]  # compiled
    assert run() == ["6.0", "1", "0"]  # loaded from the cache
    (tmp_path / "callee.py").write_text(CALLEE.format("30.0"))
    assert run() == ["60.0", "0", "1"]  # the callee changed: the caller is compiled again

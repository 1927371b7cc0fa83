import pytest

from offboard.core.config import ConfigError, load_toml, resolve_config
from offboard.core.scenario import load_scenario


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_every_shipped_scenario_loads():
    for name in ("paper_ideal", "paper_perturbed", "paper_ideal_limited"):
        sc = load_scenario(name)
        assert sc.name == name


def test_extends_merges_tables(tmp_path):
    base = resolve_config("paper_ideal")
    p = write(tmp_path, "x.toml", f'extends = "{base}"\n[gains]\nk4 = 3.0\n')
    sc = load_scenario(p)
    assert sc.gains.k4 == 3.0 and sc.gains.k1 == 0.4


def test_a_scenario_may_carry_the_simulators_tables(tmp_path):
    """docs/sim.md: a scenario's [sim_vehicle], [sim_link], [sim_failsafe] and [sim_params] are the sim's; the
    scenario loader leaves them alone (`offboard fly` once refused them as unknown)."""
    base = resolve_config("paper_ideal_pixels")
    tables = "[sim_params]\nMPC_THR_HOVER = 0.5\n[sim_link]\n[sim_failsafe]\n[sim_vehicle]\n"
    sc = load_scenario(write(tmp_path, "x.toml", f'extends = "{base}"\n{tables}'))
    assert sc.raw["sim_params"] == {"MPC_THR_HOVER": 0.5}


@pytest.mark.parametrize(
    ("patch", "pattern"),
    [
        ("[gains]\nk4 = 0.3\n", r"gains: Sigma of Lemma 3.3 is not positive definite"),
        ("[vehicle]\nmass = 0\n", r"vehicle.mass = 0: must be > 0"),
        ("[target]\ncount = 1\n", r"target.count = 1: must be >= 2"),
        ("[target]\ndirection = [0, 0, 1]\n", r"target.direction = .*horizontal"),
        ("[sim]\nintegration = 'euler'\n", r"sim.integration = 'euler': must be one of continuous, sampled"),
        ("[sim]\ndtt = 0.1\n", r"sim: unknown field\(s\) dtt"),
        ("[initial]\nposition = [1, 2]\n", r"initial.position = \[1, 2\]: must be a list of 3 numbers"),
        ("[bogus]\nx = 1\n", r"top level: unknown field\(s\) bogus"),
        ("[setpoint]\nspeed = nan\n", r"setpoint.speed = nan: must be finite"),
    ],
)
def test_bad_fields_are_named(tmp_path, patch, pattern):
    base = resolve_config("paper_ideal")
    p = write(tmp_path, "bad.toml", f'extends = "{base}"\n{patch}')
    with pytest.raises(ConfigError, match=pattern):
        load_scenario(p)


def test_broken_files(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(write(tmp_path, "a.toml", "[gains\nk1 = 1"))
    with pytest.raises(ConfigError, match="no such config file"):
        load_toml(write(tmp_path, "b.toml", 'extends = "missing.toml"\n'))
    write(tmp_path, "c.toml", 'extends = "d.toml"\n')
    with pytest.raises(ConfigError, match="cycle"):
        load_toml(write(tmp_path, "d.toml", 'extends = "c.toml"\n'))
    with pytest.raises(ConfigError, match=r"not found .*known: .*paper_ideal"):
        resolve_config("no_such_scenario")

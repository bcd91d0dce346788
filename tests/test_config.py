"""Bad configs fail with one line that names the key and the allowed range."""

import pytest
from conftest import PAPER

from qjax import config
from qjax.config import ConfigError


@pytest.mark.parametrize(
    "override, needle",
    [
        # an unknown key names the allowed ones (pydantic named none) and the closest
        ("vehicle.masss=1.5", "vehicle.masss: unknown key (did you mean mass?); allowed: preset, mass, inertia,"),
        ("vehicle.mass=-1.5", "vehicle.mass: Input should be greater than 0 (got -1.5)"),
        ("vehicle.mass=nan", "vehicle.mass: Input should be a finite number"),
        ("vehicle.mass='heavy'", "vehicle.mass: Input should be a valid number"),
        ("vehicle.com=[0.1, 0.0]", "vehicle.com"),
        ("vehicle.com=[0.3, 0.0, 0.0]", "vehicle.com: the inertia about the centre of mass"),
        ("gains.k_pxy=0", "gains.k_pxy"),
        ("sim.plant='toy'", "sim.plant: Input should be 'physical' or 'paper'"),
        ("sim.horizon=0.0105", "sim.horizon: must be a positive multiple of sim.dt"),
        # a window of part of a control period ran rounded to whole ones (0.0105 s as 10 ms)
        ("sim.final_window=0.0105", "sim.final_window: must be a positive multiple of sim.dt=0.001, got 0.0105"),
        ("sim.final_window=0.0005", "sim.final_window: must be a positive multiple of sim.dt=0.001, got 0.0005"),
        ("sim.controllers=['adaptive', 'lqr']", "sim.controllers"),
        ("simulation.dt=0.01", "simulation: unknown key; allowed: vehicle, wind,"),
        ("sim.substeps=1.5", "sim.substeps"),
        # a gain of one number or three: the error of the form given, without pydantic's member
        # names (it was 'gains.k_p_att.constrained-float: Input should be a valid number')
        ("gains.k_p_att=[1.0, -2.0, 3.0]", "gains.k_p_att.1: Input should be greater than 0 (got -2.0)"),
        ("pid.k_p=[1.0, 2.0]", "pid.k_p: needs 3 values (got [1.0, 2.0])"),
        ("gains.k_p_att='x'", "gains.k_p_att: Input should be a valid number (got 'x')"),
    ],
)
def test_bad_values_name_the_key(override, needle):
    with pytest.raises(ConfigError) as e:
        config.load(PAPER, [override])
    msg = str(e.value)
    assert needle in msg
    assert "\n" not in msg and msg.startswith(PAPER)


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="nope.toml: file not found"):
        config.load(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle\nmass = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(bad)
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        config.load(PAPER, ["vehicle.mass"])


def test_overrides_and_defaults(tmp_path):
    spec = config.load(PAPER, ["vehicle.com=[0.03,0.01,0]", "sim.plant=paper", "gains.k_p_att=[40, 41, 42]"])
    assert spec.vehicle.com == (0.03, 0.01, 0.0)
    assert spec.sim.plant == "paper"
    p = config.to_params(spec)
    assert list(p.controller.gains.k_p_att) == [40, 41, 42]
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    assert config.load(empty) == config.load(PAPER)  # paper.toml spells out the defaults

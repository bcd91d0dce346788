"""Airframes: layouts, presets with sources, RotorPy's parameter files, and the rotor
aerodynamics checked against RotorPy's own Multirotor as a test oracle."""

import ast
import dataclasses
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from rotorpy.vehicles import crazyflie_params, hummingbird_params, px4_sihsim_quadx_params  # the test extra's oracle
from rotorpy.vehicles import multirotor as rotorpy_multirotor

from qjax import config, vehicles
from qjax.rollout import rollout
from qjax.sim import plant
from qjax.sim.plant import PlantState
from qjax.sim.rotations import V3, Quat, quat_to_rot

ROTORPY = {"crazyflie": crazyflie_params.quad_params, "hummingbird": hummingbird_params.quad_params, "px4_sih": px4_sihsim_quadx_params.quad_params}


def _vehicle(table: dict):
    spec = config.validate({"vehicle": table, "sim": {"dtype": "float64"}})
    return spec, config.to_params(spec).vehicle


@pytest.mark.parametrize("name", sorted(ROTORPY))
def test_from_rotorpy_gives_the_preset(name):
    """The presets are RotorPy's files, converted by from_rotorpy: the same params leaf for leaf."""
    _, a = _vehicle(vehicles.from_rotorpy(ROTORPY[name])["vehicle"])
    _, b = _vehicle({"preset": name})
    for f in dataclasses.fields(a):
        np.testing.assert_allclose(np.asarray(getattr(a, f.name)), np.asarray(getattr(b, f.name)), rtol=1e-12, err_msg=f.name)
    assert vehicles.from_rotorpy(ROTORPY[name])["actuator"]["tau_m"] == vehicles.MOTOR_TAU[name]


def test_every_preset_loads_and_names_its_sources():
    src = inspect.getsource(vehicles)
    tree = ast.parse(src)
    presets = next(n for n in ast.walk(tree) if isinstance(n, ast.AnnAssign) and getattr(n.target, "id", "") == "PRESETS").value
    lines = src.splitlines()
    for key in presets.keys:
        comment = []
        for line in reversed(lines[: key.lineno - 1]):  # the comment block just above the key
            if not line.strip().startswith("#"):
                break
            comment.append(line)
        assert any(s in " ".join(comment) for s in ("Table I", "RotorPy", "PX4")), key.value
        spec, _ = _vehicle({"preset": key.value})
        assert spec.vehicle.preset == key.value


def _random_state(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q, rng.normal(0, 3, (n, 3)), rng.normal(0, 2, (n, 3)), rng.normal(0, 4, (n, 3))  # attitude, velocity (body), rates, wind (inertial)


WRENCH = jax.jit(plant.wrench, static_argnums=4)  # compiled once, not run op by op 200 times


@pytest.mark.parametrize("aero", [True, False])
def test_wrench_equals_rotorpy_multirotor_on_200_random_cases(aero):
    """qjax's rotor force and moment (thrust, drag moments, H-force, induced inflow, translational
    lift, flapping, parasitic drag) against RotorPy's Multirotor.compute_body_wrench on the same
    body rates, rotor speeds and air-relative velocity, every term switched on (k_flap > 0), in
    float64: relative difference <= 1e-9. qjax adds gravity, which RotorPy adds elsewhere."""
    rng = np.random.default_rng(7)
    q, v, w, wind = _random_state(rng, 200)
    for i in range(200):
        name = sorted(ROTORPY)[i % 3]
        params = {**ROTORPY[name], "k_flap": 1e-4 * rng.uniform(0.5, 2.0), "k_h": rng.uniform(0, 5e-3), "c_Dx": rng.uniform(0, 1e-2)}
        speeds = rng.uniform(0.2, 0.9, 4) * params["rotor_speed_max"]
        oracle = rotorpy_multirotor.Multirotor(params, aero=aero)
        table = vehicles.from_rotorpy(params)["vehicle"]
        if not aero:
            table = {**table, "rotor_drag": 0.0, "induced_inflow": 0.0, "translational_lift": 0.0, "flapping": 0.0, "parasitic_drag": (0.0, 0.0, 0.0)}
        spec, veh = _vehicle(table)
        bd = plant.body(veh, "general", aero)
        state = PlantState(V3(0.0, 0.0, 0.0), Quat(*q[i]), V3.of(jnp.asarray(v[i])), V3.of(jnp.asarray(w[i])))
        rot = quat_to_rot(state.quat)
        dist = plant.Disturbance(V3(0.0, 0.0, 0.0), V3(0.0, 0.0, 0.0), air=V3.of(jnp.asarray(wind[i])), drag_linear=V3(0.0, 0.0, 0.0))
        f, m = WRENCH(state, tuple(jnp.asarray(s * s) for s in speeds), bd, dist, "physical", rot)
        r = np.array([[float(c) for c in row] for row in (rot.r0, rot.r1, rot.r2)])
        airspeed = v[i] - r.T @ wind[i]
        f_o, m_o = oracle.compute_body_wrench(w[i], speeds, airspeed)
        f_o = f_o + r.T @ np.array([0.0, 0.0, -spec.vehicle.mass * 9.81])
        for got, want in ((np.array([f.x, f.y, f.z]), f_o), (np.array([m.x, m.y, m.z]), m_o)):
            assert np.linalg.norm(got - want) <= 1e-9 * np.linalg.norm(want), (name, i, got, want)


def _final(spec, controller="adaptive"):
    cfg = dataclasses.replace(spec.sim_config(), controller=config.controllers.family_of(controller))
    return jax.jit(rollout, static_argnums=1)(config.to_params(spec, controller), cfg), cfg


def test_the_general_rotor_model_reproduces_the_plus_closed_forms():
    """The paper's vehicle given as a custom layout (its four rotors at +-l on the axes, the same
    spins) runs through the general allocation and plant: the same flight to rounding."""
    base = {"sim": {"dtype": "float64", "horizon": 5.0, "trace_every": 0}}
    plus, cfg_plus = _final(config.validate(base))
    pos = [[0.3, 0.0], [0.0, 0.3], [-0.3, 0.0], [0.0, -0.3]]
    general, cfg_gen = _final(config.validate({**base, "vehicle": {"layout": "custom", "rotor_positions": pos, "rotor_spin": [-1, 1, -1, 1]}}))
    assert (cfg_plus.rotors, cfg_gen.rotors) == ("plus", "general")
    np.testing.assert_allclose(np.asarray(general.position), np.asarray(plus.position), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(general.com), np.asarray(plus.com), rtol=0, atol=1e-12)


def test_an_x_quadrotor_with_a_com_offset_converges_and_learns_its_com():
    """The CoM-offset allocation generalises: on an "x" layout the adaptive law still drives the
    position error to zero and its CoM estimate to the true offset (eq. 15)."""
    spec = config.validate({"sim": {"dtype": "float64", "horizon": 40.0, "trace_every": 0}, "vehicle": {"layout": "x", "com": [0.04, -0.02, 0.0]}})
    res, cfg = _final(spec)
    assert cfg.rotors == "general" and float(res.final_position_error) < 1e-3
    np.testing.assert_allclose(np.asarray(res.com), [0.04, -0.02], atol=2e-3)


def test_rotor_drag_makes_wind_push_a_hovering_vehicle():
    """With rotor aerodynamics on, a mean wind acts through the rotors (H-force) even with no
    body drag: the non-adaptive law is blown off its set-point downwind, the adaptive one holds
    it, and its wind estimate is the rotors' drag at hover plus the frame's, -(4 w k_d v + c_D v^2)."""
    p = vehicles.PRESETS["hummingbird"]
    table = {"preset": "hummingbird"}
    gains = vehicles.scaled_gains(0.5, (3.65e-3, 3.68e-3, 7.03e-3))  # the paper's loop bandwidths on the Hummingbird
    base = {"sim": {"dtype": "float64", "horizon": 40.0, "trace_every": 0, "controllers": ["adaptive", "non_adaptive"]}, "vehicle": table,
            "controller": {"mass_estimate": 0.5}, "wind": {"force": [0.0, 0.0, 0.0], "air_velocity": [3.0, 0.0, 0.0], "drag_linear": [0.0, 0.0, 0.0]},
            "reference": {"position": [0.0, 0.0, 1.0], "yaw_deg": 0.0}, **gains}  # fmt: skip
    spec = config.validate(base)
    adaptive, _ = _final(spec, "adaptive")
    blown, _ = _final(spec, "non_adaptive")
    hover_w = np.sqrt(0.5 * 9.81 / (4 * p["thrust_coeff"]))
    assert float(adaptive.final_position_error) < 0.01 and float(blown.position[0]) > 0.02
    assert float(adaptive.gamma_xy[0]) == pytest.approx(-(4 * hover_w * p["rotor_drag"] * 3.0 + p["parasitic_drag"][0] * 3.0**2), rel=0.01)

"""The paper's scenario (Tables I-II, Sec. IV) and the analytic steady states."""

import jax
import numpy as np
import pytest
from conftest import spec_with

from qjax import config
from qjax.rollout import NOT_SETTLED, OK, rollout_batch, summarize
from qjax.sim import analysis
from qjax.sim.params import GRAVITY


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_paper_scenario(dtype):
    spec = spec_with(f"sim.dtype='{dtype}'", "sim.trace_every=0")
    spec0 = spec_with(f"sim.dtype='{dtype}'", "vehicle.com=[0.0, 0.0, 0.0]")
    cfg = spec.sim_config()
    assert cfg.horizon == 60.0
    batch = config.stack(
        [config.to_params(spec, "adaptive"), config.to_params(spec, "non_adaptive"), config.to_params(spec0, "non_adaptive")]
    )
    res = jax.block_until_ready(rollout_batch(batch, cfg))
    assert res.final_position_error.dtype == np.dtype(dtype)
    s = {k: np.asarray(v, float) for k, v in summarize(res, cfg).items()}
    m, wind = 1.5, np.array([0.5, 0.6])

    # adaptive: errors to zero, estimates to the true values
    assert res.status[0] == OK
    assert s["final_position_error_m"][0] < 1e-3
    assert s["final_yaw_error_deg"][0] < 0.1
    assert abs(s["gamma_z_hat"][0] - m * GRAVITY) < 1e-3 * m * GRAVITY
    assert abs(np.linalg.norm(s["gamma_xy_hat"][0]) - np.linalg.norm(wind)) < 0.01 * np.linalg.norm(wind)
    np.testing.assert_allclose(s["gamma_xy_hat"][0], wind, rtol=1e-3)

    # non-adaptive: steady horizontal offset
    assert res.status[1] == NOT_SETTLED
    assert s["gamma_z_hat"][1] == pytest.approx(m * GRAVITY, rel=1e-3)  # altitude stays adaptive
    e_sim = np.asarray(res.position[1:, :2], float)
    target = np.array([1.0, 1.0])
    # r_C = 0: exactly w / (k_pxy lambda_xy) per axis
    np.testing.assert_allclose(target - e_sim[1], wind / (2.0 * 1.0), rtol=1e-2)
    # r_C = 5 cm: the derived equilibrium (the CoM's gravity moment tilts the thrust)
    pred = analysis.steady_state(config.unstack(batch, 1), cfg.plant, cfg.allocation)
    np.testing.assert_allclose(target - e_sim[0], np.asarray(pred["position_error"][:2]), rtol=1e-2)
    assert s["final_position_error_m"][1] == pytest.approx(float(pred["position_error_norm"]), rel=1e-2)
    # ... and the small-angle closed form is within a few per cent of it
    np.testing.assert_allclose(analysis.offset_small_angle(config.unstack(batch, 1)), pred["position_error"][:2], rtol=0.03)
    # both need a steady tilt against the wind
    assert s["peak_tilt_deg"][0] > 2.0 and s["peak_tilt_deg"][1] > 2.0


@pytest.mark.parametrize(
    "plant_model, alloc, factor",
    [("physical", "exact", 1.0), ("physical", "paper", 2.0), ("paper", "paper", 1.0), ("paper", "exact", 0.5)],
)
def test_com_estimate_limit(plant_model, alloc, factor):
    """Where r_C_hat converges: r (x cos^2 of the wind tilt on the physical plant) for a
    consistent pair, 2 r when the paper's shortcut allocation drives the real body, r / 2 in
    the reverse case. A CoM off both axes checks the signs of eq. (15) on x and y."""
    com = np.array([0.04, -0.03])
    spec = spec_with(
        f"sim.plant='{plant_model}'", f"sim.allocation='{alloc}'", "sim.dtype='float64'", "sim.horizon=60.0",
        "sim.trace_every=0", f"vehicle.com=[{com[0]}, {com[1]}, 0.0]",
    )
    p = config.to_params(spec, "adaptive")
    res = rollout_batch(config.stack([p]), spec.sim_config())
    com_hat = np.asarray(res.com[0])
    f = np.array([0.5, 0.6, 1.5 * GRAVITY])
    cos2 = (f[2] / np.linalg.norm(f)) ** 2 if plant_model == "physical" else 1.0
    pred = analysis.steady_state(p, plant_model, alloc)
    np.testing.assert_allclose(com_hat, pred["com_hat"], rtol=1e-4)
    # the closed form neglects the steady yaw command that the tilted CoM's gravity moment
    # needs (it unbalances rotor pairs 1-3 / 2-4 under the paper's allocation): 0.3 % here
    np.testing.assert_allclose(com_hat, factor * cos2 * com, rtol=5e-3)
    assert res.final_position_error[0] < 1e-3

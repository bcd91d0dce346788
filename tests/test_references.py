"""References: analytic derivatives against automatic differentiation, and bad input."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import PAPER

from qjax import config
from qjax.config import ConfigError
from qjax.sim import reference
from qjax.sim.params import GRAVITY

SETS = ["sim.dtype='float64'", "reference.centre=[0.5, -0.2, 1.0]", "reference.radius=1.3", "reference.period=4.0",
        "reference.climb_rate=0.2", "reference.waypoints=[[0,0,0],[1,0,1],[1,2,1],[0,1,2]]", "reference.segment_time=2.0"]  # fmt: skip


def every_kind():
    """The reference params of every kind at once (a run config of one kind refuses the others'
    fields as having no effect: ``alone=False`` builds params, not a study)."""
    return config.to_params(config.load(PAPER, SETS, alone=False)).reference


@pytest.mark.parametrize("kind", ["min_jerk", "circle", "helix", "figure8", "lissajous", "waypoints"])
def test_velocity_acceleration_and_jerk_are_the_time_derivatives(kind):
    p = every_kind()
    f = lambda t, i: reference.evaluate(kind, p, t)[i].array()  # noqa: E731
    for t in (0.3, 1.7, 3.1, 4.9):
        t = jnp.asarray(t)
        np.testing.assert_allclose(jax.jacfwd(f)(t, 0), f(t, 1), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(jax.jacfwd(f)(t, 1), f(t, 2), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(jax.jacfwd(f)(t, 2), reference.evaluate(kind, p, t).jerk.array(), rtol=1e-9, atol=1e-12)


def test_shapes_and_the_tangent_yaw():
    p = every_kind()
    ts = jnp.linspace(0.0, 4.0, 401)
    pts = np.stack([reference.evaluate("circle", p, t).position.array() for t in ts[:5]])
    assert np.allclose(np.hypot(pts[:, 0] - 0.5, pts[:, 1] + 0.2), 1.3) and np.allclose(pts[:, 2], 1.0)
    helix = reference.evaluate("helix", p, jnp.asarray(4.0)).position
    assert float(helix.z) == pytest.approx(1.0 + 0.8) and float(helix.x) == pytest.approx(0.5 + 1.3)  # one lap
    eight = np.stack([reference.evaluate("figure8", p, t).position.array() for t in ts])
    assert eight[:, 0].max() == pytest.approx(0.5 + 1.3, rel=1e-4) and eight[:, 1].max() == pytest.approx(-0.2 + 0.65, rel=1e-4)
    wp = [reference.evaluate("waypoints", p, jnp.asarray(t)).position.array() for t in (0.0, 2.0, 4.0, 6.0, 9.0)]
    np.testing.assert_allclose(wp, [[0, 0, 0], [1, 0, 1], [1, 2, 1], [0, 1, 2], [0, 1, 2]], atol=1e-12)
    for shape, kind in (((1.0, 1.0, np.pi / 2), "circle"), ((2.0, 0.5, 0.0), "figure8")):  # lissajous covers both
        q = dataclasses.replace(p, shape=jnp.asarray(shape))
        for t in (0.4, 2.2):
            np.testing.assert_allclose(reference.evaluate("lissajous", q, jnp.asarray(t)).position.array(),
                                       reference.evaluate(kind, p, jnp.asarray(t)).position.array(), atol=1e-12)  # fmt: skip
    r = reference.evaluate("circle", p, jnp.asarray(1.0), yaw_mode="tangent")
    assert float(r.yaw) == pytest.approx(float(jnp.arctan2(r.velocity.y, r.velocity.x)))


@pytest.mark.parametrize("kind", ["circle", "figure8", "waypoints"])
def test_the_laws_desired_frames_reproduce_the_acceleration_and_the_yaw(kind):
    """At zero error the laws command the reference force f = m (p'' + g e_z) along the desired
    frame's b3: qjax's frames (``yaw_frame``, the default; ``lee_frame``) give back p'' from
    R e_z |f| / m - g e_z, and the default's ZYX yaw is exactly psi_d (Lee's only to O(tilt^2))."""
    from qjax.controllers.common import lee_frame, yaw_frame
    from qjax.sim.rotations import V3, attitude

    p = every_kind()
    m = 1.5
    for t in (0.5, 2.5):
        r = reference.evaluate(kind, p, jnp.asarray(t), yaw_mode="tangent")
        acc = np.asarray(r.acceleration.array())
        f = m * (acc + np.array([0, 0, GRAVITY]))
        for frame in (yaw_frame, lee_frame):
            rot = frame(V3.of(jnp.asarray(f)), r.yaw)
            rz = np.array([float(rot.r0.z), float(rot.r1.z), float(rot.r2.z)])
            np.testing.assert_allclose(rz * np.linalg.norm(f) / m - np.array([0, 0, GRAVITY]), acc, atol=1e-12)
        yaw = float(attitude(yaw_frame(V3.of(jnp.asarray(f)), r.yaw)).psi)
        assert abs(np.angle(np.exp(1j * (yaw - float(r.yaw))))) < 1e-12


@pytest.mark.parametrize(
    "override, needle",
    [
        ("reference.radius=0.0", "reference.radius: Input should be greater than 0"),
        ("reference.period=-1.0", "reference.period: Input should be greater than 0"),
        ("reference.segment_time=0", "reference.segment_time"),
        ("reference.waypoints=[[0,0,0]]", "reference.waypoints"),
        ("reference.kind='spiral'", "reference.kind"),
        ("reference.yaw_mode='north'", "reference.yaw_mode"),
    ],
)
def test_bad_references_name_the_key(override, needle):
    with pytest.raises(ConfigError) as e:
        config.load(PAPER, [override])
    assert needle in str(e.value) and "\n" not in str(e.value)

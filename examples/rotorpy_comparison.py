"""Closed loop against RotorPy: its simulator with its SE3Control on the AscTec Hummingbird along
a circle in a constant wind, beside qjax's geometric law (Lee's desired frame) on the same
preset with the same gains. Prints the position difference over 10 s.

    python3 examples/rotorpy_comparison.py        (needs the test extra: pip install -e ".[test]")

Same on both sides: the vehicle (qjax's "hummingbird" preset is RotorPy's file), rotor
aerodynamics on, wind (2, 1, 0) m/s, circle of radius 1 m at 1 m height, period 5 s, yaw 0,
start on the reference, control at 1 kHz from the true state, SE3Control's gains in qjax's
force and moment units (k_x = m kp_pos, k_R = J kp_att, ...), first-order motors of 5 ms.
"""

from __future__ import annotations

import math

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from rotorpy.controllers.quadrotor_control import SE3Control  # noqa: E402
from rotorpy.environments import Environment  # noqa: E402
from rotorpy.trajectories.circular_traj import ThreeDCircularTraj  # noqa: E402
from rotorpy.vehicles.hummingbird_params import quad_params  # noqa: E402
from rotorpy.vehicles.multirotor import Multirotor  # noqa: E402
from rotorpy.wind.default_winds import ConstantWind  # noqa: E402

from qjax import config  # noqa: E402
from qjax.rollout import rollout  # noqa: E402

T_FINAL, PERIOD, RADIUS, WIND = 10.0, 5.0, 1.0, (2.0, 1.0, 0.0)


def rotorpy_run():
    w = 2 * math.pi / PERIOD
    hover = math.sqrt(quad_params["mass"] * 9.81 / (4 * quad_params["k_eta"]))
    x0 = {"x": np.array([RADIUS, 0.0, 1.0]), "v": np.array([0.0, RADIUS * w, 0.0]), "q": np.array([0.0, 0.0, 0.0, 1.0]), "w": np.zeros(3),
          "wind": np.array(WIND), "rotor_speeds": np.full(4, hover)}  # fmt: skip
    env = Environment(vehicle=Multirotor(quad_params, initial_state=x0), controller=SE3Control(quad_params),
                      trajectory=ThreeDCircularTraj(center=np.array([0.0, 0.0, 1.0]), radius=np.array([RADIUS, RADIUS, 0.0]), freq=np.full(3, 1 / PERIOD)),
                      wind_profile=ConstantWind(*WIND), sim_rate=1000)  # fmt: skip
    out = env.run(t_final=T_FINAL, plot=False, animate_bool=False, verbose=False)
    return np.asarray(out["time"]), np.asarray(out["state"]["x"]), np.asarray(out["flat"]["x"])


def qjax_run():
    m, j = quad_params["mass"], np.array([quad_params["Ixx"], quad_params["Iyy"], quad_params["Izz"]])
    kp, kd = np.array([6.5, 6.5, 15.0]), np.array([4.0, 4.0, 9.0])  # SE3Control's
    raw = {
        "vehicle": {"preset": "hummingbird"}, "actuator": {"tau_m": quad_params["tau_m"]},
        "wind": {"force": [0.0, 0.0, 0.0], "air_velocity": list(WIND), "drag_linear": [0.0, 0.0, 0.0]},
        "controller": {"mass_estimate": m},
        "geometric": {"k_x": list(m * kp), "k_v": list(m * kd), "k_r": list(j * quad_params["kp_att"]), "k_w": list(j * quad_params["kd_att"]),
                      "desired_frame": "lee"},
        "reference": {"kind": "circle", "centre": [0.0, 0.0, 1.0], "radius": RADIUS, "period": PERIOD, "yaw_deg": 0.0},
        "initial": {"position": [RADIUS, 0.0, 1.0], "velocity": [0.0, RADIUS * 2 * math.pi / PERIOD, 0.0]},
        "sim": {"dtype": "float64", "horizon": T_FINAL, "trace_every": 10, "controllers": ["geometric"]},
    }  # fmt: skip
    spec = config.validate(raw, "rotorpy_comparison")
    cfg = spec.sim_config()
    import dataclasses

    res = jax.jit(rollout, static_argnums=1)(config.to_params(spec, "geometric"), dataclasses.replace(cfg, controller="geometric"))
    return np.asarray(res.trace.t), np.asarray(res.trace.position), np.asarray(res.trace.position_d)


def main():
    t_r, x_r, ref_r = rotorpy_run()
    t_q, x_q, ref_q = qjax_run()
    x_r_at = np.stack([np.interp(t_q, t_r, x_r[:, i]) for i in range(3)], axis=1)
    d = np.linalg.norm(x_q - x_r_at, axis=1)
    e_q = np.linalg.norm(x_q - ref_q, axis=1)
    e_r = np.linalg.norm(x_r - ref_r, axis=1)
    print(f"position difference qjax - RotorPy over {T_FINAL:g} s: max {d.max() * 1000:.2f} mm, RMS {np.sqrt(np.mean(d**2)) * 1000:.2f} mm, "
          f"at {T_FINAL:g} s {d[-1] * 1000:.2f} mm")  # fmt: skip
    print(f"tracking error: qjax max {e_q.max() * 1000:.1f} mm, RMS {np.sqrt(np.mean(e_q**2)) * 1000:.1f} mm; "
          f"RotorPy max {e_r.max() * 1000:.1f} mm, RMS {np.sqrt(np.mean(e_r**2)) * 1000:.1f} mm")  # fmt: skip


if __name__ == "__main__":
    main()

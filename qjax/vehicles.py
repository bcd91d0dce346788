"""Airframes: rotor layouts, presets with cited parameters, and RotorPy parameter dictionaries.

A preset is the ``[vehicle]`` table of a real airframe (``vehicle.preset = "hummingbird"``; keys
given beside it override the preset's). Every number is the value of the source named beside
it. Rotor positions are body x-y from the geometric centre O_b (x forward, y left, z up, the
frame of :mod:`qjax.sim.plant`); a rotor's spin is the sign of its drag moment along z_b.
RotorPy's body frame is the same (z up, its origin at the CoM); its ``rotor_directions`` are
these spins.
"""

from __future__ import annotations

import math

import numpy as np

S = math.sqrt(0.5)
# layouts by name: rotor positions / arm length, counter-clockwise seen from above, and spins
LAYOUTS = {
    "+": (((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)), (-1, 1, -1, 1)),  # the paper's (qjax.sim.allocation)
    "x": (((S, S), (-S, S), (-S, -S), (S, -S)), (-1, 1, -1, 1)),
}

# RotorPy 3.0.0 (Folk et al., rotorpy/vehicles/*_params.py) lists rotors r1..r4 with these
# positions (its files write cos 45 deg as 0.70710678118); its Crazyflie and Hummingbird files
# put r1 at front-left and go clockwise
_C = 0.70710678118
_ROTORPY_X = ((_C, _C), (_C, -_C), (-_C, -_C), (-_C, _C))

PRESETS: dict[str, dict] = {
    # Table I of the paper (its "+" quadrotor with the CoM offset of its simulation study); the
    # rotor constants b = d = 1 are the paper's normalised ones
    "paper": {"mass": 1.5, "inertia": (0.025, 0.025, 0.025), "arm_length": 0.30, "thrust_coeff": 1.0, "drag_coeff": 1.0,
              "com": (0.05, 0.0, 0.0), "layout": "+"},
    # Bitcraze Crazyflie 2.x: RotorPy 3.0.0 rotorpy/vehicles/crazyflie_params.py, whose thrust and
    # yaw-moment coefficients cite Förster, "System Identification of the Crazyflie 2.0 Nano
    # Quadrocopter" (ETH Zurich, 2015); its rotor drag and inflow coefficients, speed range and
    # motor time constant (0.072 s, Eschmann et al. 2024) are RotorPy's
    "crazyflie": {"mass": 0.03, "inertia": (1.43e-5, 1.43e-5, 2.89e-5), "com": (0.0, 0.0, 0.0), "layout": "custom",
                  "rotor_positions": tuple((0.043 * x, 0.043 * y) for x, y in _ROTORPY_X), "rotor_spin": (1, -1, 1, -1),
                  "thrust_coeff": 2.3e-8, "drag_coeff": 7.8e-10, "rotor_drag": 10.2506e-7, "induced_inflow": 7.553e-7,
                  "translational_lift": 0.0, "flapping": 0.0, "parasitic_drag": (0.0, 0.0, 0.0),
                  "min_rotor_speed_sq": 0.0, "max_rotor_speed_sq": 2500.0**2},
    # AscTec Hummingbird: RotorPy 3.0.0 rotorpy/vehicles/hummingbird_params.py (its sources: a UNM
    # thesis on the Hummingbird and IEEE 7991501); motor time constant 0.005 s there
    "hummingbird": {"mass": 0.5, "inertia": (3.65e-3, 3.68e-3, 7.03e-3), "com": (0.0, 0.0, 0.0), "layout": "custom",
                    "rotor_positions": tuple((0.17 * x, 0.17 * y) for x, y in _ROTORPY_X), "rotor_spin": (1, -1, 1, -1),
                    "thrust_coeff": 5.57e-6, "drag_coeff": 1.36e-7, "rotor_drag": 1.19e-4, "induced_inflow": 2.32e-4,
                    "translational_lift": 3.39e-3, "flapping": 0.0, "parasitic_drag": (0.5e-2, 0.5e-2, 1e-2),
                    "min_rotor_speed_sq": 0.0, "max_rotor_speed_sq": 1500.0**2},
    # PX4's SIH quadrotor (the 10040_sihsim_quadx airframe's SIH_* parameters), as RotorPy 3.0.0
    # rotorpy/vehicles/px4_sihsim_quadx_params.py states them: 1 kg, rotors at (+-0.17, +-0.17) m
    # in PX4's motor order; motor time constant 0.05 s (SIH_T_TAU)
    "px4_sih": {"mass": 1.0, "inertia": (0.025, 0.025, 0.030), "com": (0.0, 0.0, 0.0), "layout": "custom",
                "rotor_positions": ((0.17, -0.17), (-0.17, 0.17), (0.17, 0.17), (-0.17, -0.17)), "rotor_spin": (-1, -1, 1, 1),
                "thrust_coeff": 5e-6, "drag_coeff": 1e-7, "parasitic_drag": (1e-2, 1e-2, 1e-2),
                "min_rotor_speed_sq": 0.0, "max_rotor_speed_sq": 1000.0**2},
}
# the motor time constant of each preset's source (qjax's actuator.tau_m acts on w^2, RotorPy's on w)
MOTOR_TAU = {"crazyflie": 0.072, "hummingbird": 0.005, "px4_sih": 0.05}


def geometry(layout: str, arm_length: float, positions=None, spins=None) -> tuple[float, np.ndarray, np.ndarray]:
    """``(arm_length, rotor_dir (4, 2), rotor_spin (4,))`` of a named or custom layout; a custom
    layout's arm length is its farthest rotor's distance from O_b."""
    if layout == "custom":
        pos = np.asarray(positions, float)
        arm = float(np.max(np.hypot(pos[:, 0], pos[:, 1])))
        return arm, pos / arm, np.asarray(spins if spins is not None else LAYOUTS["+"][1], float)
    dirs, default_spins = LAYOUTS[layout]
    return arm_length, np.asarray(dirs, float), np.asarray(spins if spins is not None else default_spins, float)


def from_rotorpy(params: dict) -> dict:
    """A ``[vehicle]`` table (and the motor time constant, for ``[actuator]``) from a RotorPy
    parameter dictionary (``rotorpy.vehicles.hummingbird_params.quad_params`` and the like):
    ``{"vehicle": {...}, "actuator": {"tau_m": ...}}``. RotorPy's origin is the CoM, so the CoM
    offset is zero; rotors must lie in the plane of the CoM and be four."""
    p = params
    if int(p.get("num_rotors", 4)) != 4:
        raise ValueError(f"from_rotorpy: qjax models four rotors, got num_rotors = {p['num_rotors']}")
    pos = np.array([np.asarray(p["rotor_pos"][k], float) for k in sorted(p["rotor_pos"])])
    if pos.shape != (4, 3) or np.any(pos[:, 2] != 0):
        raise ValueError("from_rotorpy: the rotors must lie in the CoM's x-y plane (rotor_pos z = 0)")
    inertia = ((p["Ixx"], p.get("Ixy", 0.0), p.get("Ixz", 0.0)), (p.get("Ixy", 0.0), p["Iyy"], p.get("Iyz", 0.0)),
               (p.get("Ixz", 0.0), p.get("Iyz", 0.0), p["Izz"]))  # fmt: skip
    vehicle = {
        "mass": float(p["mass"]), "inertia": tuple(tuple(float(x) for x in row) for row in inertia), "com": (0.0, 0.0, 0.0), "layout": "custom",
        "rotor_positions": tuple((float(x), float(y)) for x, y, _ in pos), "rotor_spin": tuple(int(s) for s in p["rotor_directions"]),
        "thrust_coeff": float(p["k_eta"]), "drag_coeff": float(p["k_m"]), "rotor_drag": float(p.get("k_d", 0.0)),
        "induced_inflow": float(p.get("k_z", 0.0)), "translational_lift": float(p.get("k_h", 0.0)), "flapping": float(p.get("k_flap", 0.0)),
        "parasitic_drag": (float(p.get("c_Dx", 0.0)), float(p.get("c_Dy", 0.0)), float(p.get("c_Dz", 0.0))),
        "min_rotor_speed_sq": float(p.get("rotor_speed_min", 0.0)) ** 2, "max_rotor_speed_sq": float(p.get("rotor_speed_max", math.inf)) ** 2,
    }  # fmt: skip
    return {"vehicle": vehicle, "actuator": {"tau_m": float(p["tau_m"])} if "tau_m" in p else {}}


# how a gain scales with the airframe, by its unit: so that each loop keeps the paper's
# bandwidths (dynamic similarity: a force gain per unit mass, a moment gain per unit inertia)
_WITH_MASS = ("N/m", "N s/m", "N/(m s)", "N")
_WITH_INERTIA = ("N m/rad", "N m s/rad")
_PER_MASS = ("m/N", "m^2/(kg s^2)")


def scaled_gains(mass: float, inertia, tables=None) -> dict:
    """The built-in laws' default gains (or those of ``tables``) rescaled from the paper's
    vehicle (Table I) to one of ``mass`` and diagonal ``inertia``: force gains times m / m_0,
    moment gains times J / J_0 per axis, adaptation gains (m/N) times m_0 / m, rates unchanged.
    Returns ``{table: {gain: value}}`` for a config (e.g. an ``--override`` file)."""
    from qjax.controllers import registry

    m0, j0 = PRESETS["paper"]["mass"], np.asarray(PRESETS["paper"]["inertia"], float)
    j = np.asarray(inertia, float)
    out: dict = {}
    for table, (_, schema) in registry().tables().items():
        if tables is not None and table not in tables:
            continue
        for g in schema.describe():
            value = g["default"]
            if not isinstance(value, (int, float, tuple, list)) or isinstance(value, bool):
                continue
            v = np.broadcast_to(np.asarray(value, float), (3,)) if g["unit"] in _WITH_INERTIA else np.asarray(value, float)
            factor = mass / m0 if g["unit"] in _WITH_MASS else m0 / mass if g["unit"] in _PER_MASS else j / j0 if g["unit"] in _WITH_INERTIA else 1.0
            scaled = v * factor
            out.setdefault(table, {})[g["name"]] = float(scaled) if scaled.ndim == 0 else [float(x) for x in scaled]
    return out

"""Units and labels of the swept parameters, stated once for the report's tables and every
figure (``axis_label("wind.force.norm") == "wind.force.norm [N]"``)."""

from __future__ import annotations

UNITS = {
    "wind.force": "N", "wind.moment": "N m", "vehicle.com": "m", "vehicle.mass": "kg", "vehicle.inertia": "kg m^2",
    "vehicle.arm_length": "m", "vehicle.max_rotor_speed_sq": "N / b", "controller.max_tilt": "rad",
    "controller.gamma_z0": "N", "controller.gamma_xy0": "N", "controller.com0": "m", "reference.position": "m",
    "reference.yaw": "rad", "reference.duration": "s", "initial.position": "m", "initial.euler": "rad",
    "initial.velocity": "m/s", "initial.omega": "rad/s", "controller.gains.lambda_z": "1/s", "controller.gains.lambda_xy": "1/s",
    "controller.gains.k_pz": "N s/m", "controller.gains.k_pxy": "N s/m", "controller.gains.k_p_att": "N m/rad",
    "controller.gains.k_v_att": "N m s/rad", "controller.gains.k_rc": "m/(rad s)",
    "wind.air_velocity": "m/s", "wind.step_velocity": "m/s", "wind.step_time": "s", "wind.turbulence.sigma": "m/s",
    "wind.turbulence.length": "m", "wind.turbulence.intensity": "x sigma", "wind.gust.peak": "m/s", "wind.gust.onset": "s",
    "wind.gust.length": "s", "payload.mass": "kg", "payload.time": "s", "payload.position": "m",
    "actuator.delay_steps": "control periods", "actuator.tau_m": "s", "actuator.fault_time": "s",
    "sensors.noise_std.position": "m", "sensors.noise_std.velocity": "m/s", "sensors.noise_std.attitude": "rad",
    "sensors.noise_std.rates": "rad/s",
}  # fmt: skip


def axis_label(col: str) -> str:
    """A column name with its unit, e.g. ``wind.force.norm [N]``, ``wind.force.direction_deg [deg]``."""
    if col.endswith("_deg"):
        return f"{col} [deg]"
    path = next((p for p in sorted(UNITS, key=len, reverse=True) if col == p or col.startswith(p + ".")), None)
    return f"{col} [{UNITS[path]}]" if path else col

"""Parameter pytrees: everything a rollout reads that may be swept, batched or differentiated.

All fields are arrays (traced leaves). Shapes are for one vehicle; a batch adds a leading axis
``N`` to every leaf. Units are SI; angles are radians unless a name says ``_deg``.
"""

from __future__ import annotations

import jax.numpy as jnp

from qjax.sim.pytrees import Table, pytree


@pytree
class Vehicle:
    """True vehicle (Table I). The plant uses these; the controller only sees what the paper's
    controller sees (``b``, ``d``, ``l`` are "known" in Table I, the CoM and the mass are not)."""

    mass: jnp.ndarray  # () kg
    inertia: jnp.ndarray  # (3, 3) kg m^2, about the geometric centre O_b, body axes (I_Ob)
    arm_length: jnp.ndarray  # () m, l: O_b to each rotor axis
    thrust_coeff: jnp.ndarray  # () N s^2 / rad^2, b in f = b w^2
    drag_coeff: jnp.ndarray  # () N m s^2 / rad^2, d in tau = d w^2
    com: jnp.ndarray  # (3,) m, r_C: centre of mass in the body frame, from O_b
    max_rotor_speed_sq: jnp.ndarray  # () rad^2/s^2, upper clip of w^2 (inf: none)
    min_rotor_speed_sq: jnp.ndarray  # () rad^2/s^2, lower clip of w^2 (0: none)
    # the rotors (SimConfig.rotors = "general"; the "+" closed form reads only arm_length)
    rotor_dir: jnp.ndarray  # (4, 2) hub positions in the body x-y plane from O_b, divided by arm_length
    rotor_spin: jnp.ndarray  # (4,) +1: the rotor's drag moment is along +z_b, -1: along -z_b
    # rotor aerodynamics as RotorPy models them (SimConfig.rotor_aero), w = sqrt(u) in rad/s and
    # v_i the air-relative velocity of hub i in body axes
    rotor_drag: jnp.ndarray  # () k_d, N/(rad/s m/s): H-force -w k_d (v_ix, v_iy)
    induced_inflow: jnp.ndarray  # () k_z, N/(rad/s m/s): -w k_z v_iz along z_b
    translational_lift: jnp.ndarray  # () k_h, N/(m/s)^2: k_h (v_ix^2 + v_iy^2) along z_b
    flapping: jnp.ndarray  # () k_flap, N m/(rad/s m/s): moment -k_flap w (v_i x e_z)
    parasitic_drag: jnp.ndarray  # (3,) c_D, N/(m/s)^2: -|v_C| c_D * v_C at the CoM, body axes


@pytree
class Turbulence:
    """Dryden turbulence (:mod:`qjax.sim.scenarios`), on with ``SimConfig.turbulence``."""

    sigma: jnp.ndarray  # (3,) m/s, intensities of u, v, w
    length: jnp.ndarray  # (3,) m, scale lengths L_u, L_v, L_w
    intensity: jnp.ndarray  # () multiplier of sigma (a scalar axis for sweeps)
    speed_floor: jnp.ndarray  # () m/s, V = max(|mean wind|, speed_floor)


@pytree
class Gust:
    """A "1 - cos" gust of the air velocity, on with ``SimConfig.gust``."""

    onset: jnp.ndarray  # () s
    length: jnp.ndarray  # () s, duration; the peak is at onset + length / 2
    peak: jnp.ndarray  # () m/s
    direction: jnp.ndarray  # (3,) inertial, normalised in use


@pytree
class Wind:
    """Disturbances from the air.

    ``force``/``moment``: the paper's constant gamma_vW of eq. (4), inertial frame. Sign: as in
    the paper, gamma enters eq. (3) on the left-hand side, so the force the air applies to the
    vehicle is ``-force`` (and the moment ``-moment``). With this sign the adaptive estimates
    converge to ``+force``: gamma_z_hat -> m g + force_z, gamma_xy_hat -> force_xy.

    The rest is the air-velocity model (``SimConfig.air``): a mean wind with a step or ramp, a
    gust and turbulence, acting through linear and quadratic drag (see
    :mod:`qjax.sim.scenarios`).
    """

    force: jnp.ndarray  # (3,) N, inertial
    moment: jnp.ndarray  # (3,) N m, inertial
    air_velocity: jnp.ndarray  # (3,) m/s, inertial mean wind
    drag_linear: jnp.ndarray  # (3,) N s/m, body-axis diagonal K_lin
    drag_quadratic: jnp.ndarray  # (3,) N s^2/m^2, body-axis diagonal K_quad
    step_time: jnp.ndarray  # () s, the mean wind changes by step_velocity from here
    step_velocity: jnp.ndarray  # (3,) m/s
    step_ramp: jnp.ndarray  # () s, ramp length (0: a step)
    turbulence: Turbulence
    gust: Gust


@pytree
class Gains:
    """Table II gains. Attitude gains act as moment = k_p * angle error - k_v * angle rate
    (N m/rad, N m s/rad), the reading that reproduces the paper (see README)."""

    lambda_z: jnp.ndarray  # () 1/s
    k_pz: jnp.ndarray  # () N s/m
    k_gamma_z: jnp.ndarray  # () adaptation: d(gamma_z_hat)/dt = s_z / k_gamma_z
    lambda_xy: jnp.ndarray  # () 1/s
    k_pxy: jnp.ndarray  # () N s/m
    k_gamma_xy: jnp.ndarray  # ()
    k_p_att: jnp.ndarray  # (3,) N m/rad, roll, pitch, yaw
    k_v_att: jnp.ndarray  # (3,) N m s/rad
    k_rc: jnp.ndarray  # () m/(rad s), CoM estimation rate, eq. (15)


@pytree
class FullGains:
    """Mass adaptation of ``adaptive_full``: ``d(m_hat)/dt = a_r . s / k_mass`` per channel, with
    the regressor ``a_r`` in m/s^2 and ``s`` in m/s (see :mod:`qjax.controllers.adaptive_full`)."""

    k_mass_z: jnp.ndarray  # () vertical channel, regressor z''_d + lambda_z e'_z + g
    k_mass_xy: jnp.ndarray  # () horizontal channel, regressor p''_d + lambda_xy e'


@pytree
class PidGains:
    """Position PID over the Table II attitude PD (:mod:`qjax.controllers.pid`)."""

    k_p: jnp.ndarray  # (3,) N/m
    k_d: jnp.ndarray  # (3,) N s/m
    k_i: jnp.ndarray  # (3,) N/(m s)
    i_max: jnp.ndarray  # (3,) N, clamp of the integral term (anti-windup)


@pytree
class GeometricGains:
    """SE(3) tracking (:mod:`qjax.controllers.geometric`), in force and moment units."""

    k_x: jnp.ndarray  # (3,) N/m
    k_v: jnp.ndarray  # (3,) N s/m
    k_i: jnp.ndarray  # (3,) N/(m s), geometric_integral only
    i_max: jnp.ndarray  # (3,) N, clamp of the integral term
    k_r: jnp.ndarray  # (3,) N m/rad, attitude
    k_w: jnp.ndarray  # (3,) N m s/rad, body rates
    lee_frame: jnp.ndarray  # () 1: Lee's desired frame (heading projected normal to b3); 0: b1 in the heading's vertical plane


@pytree
class Controller:
    """Controller settings. The adaptation switches are data (0 or 1), so the adaptive law and
    its non-adaptive baseline run side by side in one ``vmap`` batch."""

    gains: Gains
    adapt_z: jnp.ndarray  # () 1: altitude adaptation (12) on
    adapt_xy: jnp.ndarray  # () 1: horizontal adaptation (14) on
    adapt_com: jnp.ndarray  # () 1: CoM estimation (15) on
    gamma_z0: jnp.ndarray  # () N, initial gamma_z_hat (initial mass estimate times g)
    gamma_xy0: jnp.ndarray  # (2,) N, initial gamma_xy_hat
    com0: jnp.ndarray  # (2,) m, initial r_C_hat (x, y)
    max_tilt: jnp.ndarray  # () rad, clip of the desired roll/pitch extracted from (13)
    thrust_coeff: jnp.ndarray  # () b the allocation assumes (default: the vehicle's)
    drag_coeff: jnp.ndarray  # () d the allocation assumes
    arm_length: jnp.ndarray  # () l the allocation assumes
    inertia: jnp.ndarray  # (3,) kg m^2, the diagonal inertia the feedforward laws assume
    adaptive_full: FullGains
    pid: PidGains
    geometric: GeometricGains
    plugins: Table  # the gains tables of laws registered from outside qjax ({} when none is listed)


@pytree
class Reference:
    """Set-point / trajectory parameters (the kind is static: SimConfig.reference)."""

    position: jnp.ndarray  # (3,) m, target position of O_b
    yaw: jnp.ndarray  # () rad, target yaw
    start_position: jnp.ndarray  # (3,) m, start of a min_jerk transition
    start_yaw: jnp.ndarray  # () rad
    duration: jnp.ndarray  # () s, length of a min_jerk transition
    centre: jnp.ndarray  # (3,) m, of a circle, helix or figure-eight
    radius: jnp.ndarray  # () m
    period: jnp.ndarray  # () s, one lap
    climb_rate: jnp.ndarray  # () m/s, of a helix
    shape: jnp.ndarray  # (3,) (k, b, delta) of a lissajous curve
    waypoints: jnp.ndarray  # (K, 3) m, flown as min-jerk segments
    segment_time: jnp.ndarray  # () s per waypoint segment


@pytree
class Initial:
    """Initial plant state."""

    position: jnp.ndarray  # (3,) m
    euler: jnp.ndarray  # (3,) rad, ZYX
    velocity: jnp.ndarray  # (3,) m/s, inertial
    omega: jnp.ndarray  # (3,) rad/s, body


@pytree
class Payload:
    """A point mass attached or released in flight (``SimConfig.payload``)."""

    mass: jnp.ndarray  # () kg
    position: jnp.ndarray  # (3,) m, body frame, from O_b
    time: jnp.ndarray  # () s, the event


@pytree
class Sensors:
    """What the controller measures: ``y = x + bias + noise`` (``SimConfig.sensors``).
    Groups: position (m), inertial velocity (m/s), ZYX attitude (rad), body rates (rad/s)."""

    noise_std: jnp.ndarray  # (4, 3) white noise per measurement
    bias: jnp.ndarray  # (4, 3) initial (constant) bias
    bias_walk: jnp.ndarray  # (4, 3) random-walk intensity, per sqrt(s)
    delay_steps: jnp.ndarray  # () control periods from measurement to controller, whole number <= SimConfig.max_measurement_delay


@pytree
class Actuator:
    """Motors and their command path (see :mod:`qjax.sim.scenarios`)."""

    tau_m: jnp.ndarray  # () s, first-order motor time constant (SimConfig.motor_lag)
    effectiveness: jnp.ndarray  # (4,) per-rotor thrust and drag factor from fault_time (SimConfig.rotor_fault)
    fault_time: jnp.ndarray  # () s
    delay_steps: jnp.ndarray  # () control periods of latency, whole number <= SimConfig.max_delay


@pytree
class Noise:
    """The key of a rollout's randomness: ``fold_in(key(seed), sample)`` (integers)."""

    seed: jnp.ndarray  # () uint32
    sample: jnp.ndarray  # () uint32


@pytree
class Params:
    vehicle: Vehicle
    wind: Wind
    controller: Controller
    reference: Reference
    initial: Initial
    payload: Payload
    sensors: Sensors
    actuator: Actuator
    noise: Noise


GRAVITY = 9.81  # m/s^2, |g^I| of the paper

"""External forces on the tool: pure functions of time (and, for contact, of the tool's state).

Every profile is a pytree of arrays, so a batch of profiles is a pytree with a leading axis and
`jax.vmap` runs them in one call. All forces are in the world frame, in N, applied at the RCM
point of the tool (the trocar contact).

Amplitudes used by the shipped scenarios (the thesis prints none; see `DEFAULT_AMPLITUDES`).
The rates are physiological textbook values: resting adult breathing 12-20 breaths/min
(0.2-0.33 Hz; 0.25 Hz used) and heart rate 60-100 beats/min (1.2 Hz used). The magnitudes are
assumptions, stated as such, not measurements: 2 N lateral breathing load and 0.5 N heartbeat
load on the tool at the port, 3 N constant; an abdominal-wall stiffness across the tool of
300 N/m with 5 N*s/m damping and a 5 mm breathing excursion of the incision, which give contact
forces of about 1 N. Sweeps over these values (see `sweeps/`) show how the conclusions depend
on them.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike, DTypeLike

from rcm_jax.core.trocar import shaft_direction

DEFAULT_AMPLITUDES = dict(
    constant_N=3.0,
    square_N=2.0,
    square_Hz=0.25,
    breathing_N=2.0,
    breathing_Hz=0.25,
    heartbeat_N=0.5,
    heartbeat_Hz=1.2,
    contact_stiffness_N_per_m=300.0,
    contact_damping_Ns_per_m=5.0,
    incision_motion_m=0.005,
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ForceProfile:
    """A world-frame force `f(t)`: (3,) N, zero before `t_on`, then the sum of

    `constant + square_amp * sign(sin(2 pi square_hz s)) + sine_amp * sin(2 pi sine_hz s)
    + sine2_amp * sin(2 pi sine2_hz s) + ramp_rate * min(s, ramp_duration)`, s = t - t_on.

    constant, square_amp, sine_amp, sine2_amp: (3,) N; ramp_rate: (3,) N/s;
    square_hz, sine_hz, sine2_hz: () Hz; ramp_duration, t_on: () s.
    """

    constant: jax.Array
    square_amp: jax.Array
    square_hz: jax.Array
    sine_amp: jax.Array
    sine_hz: jax.Array
    sine2_amp: jax.Array
    sine2_hz: jax.Array
    ramp_rate: jax.Array
    ramp_duration: jax.Array
    t_on: jax.Array

    def __call__(self, t: ArrayLike) -> jax.Array:
        """f(t) (see `force_at`): t () s -> (3,) N, world frame."""
        return force_at(self, t)

    @property
    def amplitude(self) -> jax.Array:
        """() N, the scale of the profile: a bound on |f(t)|, reached by a single-direction
        profile (a 2 N sine along any unit direction has amplitude 2 N).

        The norm of the summed component magnitudes, |f_i| <= sum_k |a_k,i|, not the largest
        single component: that made an oblique 2 N force (direction [0.6, 0.8, 0]) count as
        1.6 N and inflated every relative error by 1.25."""
        peak = (
            jnp.abs(self.constant)
            + jnp.abs(self.square_amp)
            + jnp.abs(self.sine_amp)
            + jnp.abs(self.sine2_amp)
            + jnp.abs(self.ramp_rate) * self.ramp_duration
        )
        return jnp.sqrt(jnp.sum(peak**2))


def force_at(profile: ForceProfile, t: ArrayLike) -> jax.Array:
    """The profile's force at a time. t: () s. Returns f(t): (3,) N, world frame."""
    s = t - profile.t_on
    two_pi = 2.0 * jnp.pi
    f = (
        profile.constant
        + profile.square_amp * jnp.sign(jnp.sin(two_pi * profile.square_hz * s))
        + profile.sine_amp * jnp.sin(two_pi * profile.sine_hz * s)
        + profile.sine2_amp * jnp.sin(two_pi * profile.sine2_hz * s)
        + profile.ramp_rate * jnp.clip(s, 0.0, profile.ramp_duration)
    )
    return jnp.where(s >= 0.0, f, jnp.zeros_like(f))


def no_force(dtype: DTypeLike | None = None) -> ForceProfile:
    """The zero `ForceProfile`: every field 0 ((3,) N, N/s or () Hz, s leaves of `dtype`; None:
    JAX's default float); the other profiles start from it."""
    dtype = dtype or jax.dtypes.canonicalize_dtype(float)
    z3, z = _leaf(np.zeros(3), dtype), _leaf(0.0, dtype)
    return ForceProfile(z3, z3, z, z3, z, z3, z, z3, z, z)


def _leaf(x: ArrayLike, dtype) -> jax.Array:
    """x as an array of `dtype`; a host value (Python, NumPy) is converted on the host, so that
    no program is compiled and run for it (the same rounding)."""
    if isinstance(x, jax.Array):
        return jnp.asarray(x, dtype)
    return jnp.asarray(np.asarray(x, dtype), dtype)


def _direction(axis: str | ArrayLike, dtype) -> jax.Array | np.ndarray:
    """The (3,) direction of `axis` in `dtype`: a host array unless `axis` is a JAX array."""
    if isinstance(axis, str):
        try:
            return np.eye(3, dtype=dtype)["xyz".index(axis)]
        except ValueError:
            raise ValueError(f"axis: expected 'x', 'y' or 'z', got {axis!r}") from None
    if isinstance(axis, jax.Array):
        return axis.astype(dtype)
    axis = np.asarray(axis)  # JAX's canonical dtype first, as jnp.asarray(axis) would give
    return axis.astype(jax.dtypes.canonicalize_dtype(axis.dtype)).astype(dtype)


def _times(amplitude: ArrayLike, u) -> jax.Array:
    """amplitude * u with JAX's promotion; on the host where both are host values."""
    if isinstance(amplitude, jax.Array) or isinstance(u, jax.Array):
        return amplitude * jnp.asarray(u)
    dt = jnp.result_type(amplitude, u)
    return jnp.asarray(np.asarray(amplitude, dt) * np.asarray(u, dt), dt)


def constant(
    amplitude: ArrayLike,
    axis: str | ArrayLike = "x",
    t_on: ArrayLike = 0.0,
    dtype: DTypeLike | None = None,
) -> ForceProfile:
    """A constant force from t_on. amplitude: () N.

    axis: 'x', 'y', 'z' (world axes) or a (3,) direction, not normalised (the force is the
    amplitude times it); t_on: () s, the onset; dtype: of the leaves (None: JAX's default).
    Returns the `ForceProfile` (world frame, N).
    """
    p = no_force(dtype)
    u = _direction(axis, p.constant.dtype)
    return dataclasses.replace(p, constant=_times(amplitude, u), t_on=_leaf(t_on, p.t_on.dtype))


def square(
    amplitude: ArrayLike,
    hz: ArrayLike,
    axis: str | ArrayLike = "x",
    t_on: ArrayLike = 0.0,
    dtype: DTypeLike | None = None,
) -> ForceProfile:
    """A square wave +-amplitude from t_on. amplitude: () N; hz: () Hz.

    axis: 'x', 'y', 'z' (world axes) or a (3,) direction, not normalised (the force is the
    amplitude times it); t_on: () s, the onset; dtype: of the leaves (None: JAX's default).
    Returns the `ForceProfile` (world frame, N).
    """
    p = no_force(dtype)
    u = _direction(axis, p.constant.dtype)
    return dataclasses.replace(
        p,
        square_amp=_times(amplitude, u),
        square_hz=_leaf(hz, p.t_on.dtype),
        t_on=_leaf(t_on, p.t_on.dtype),
    )


def sine(
    amplitude: ArrayLike,
    hz: ArrayLike,
    axis: str | ArrayLike = "x",
    t_on: ArrayLike = 0.0,
    dtype: DTypeLike | None = None,
) -> ForceProfile:
    """A sine from t_on: breathing (0.2-0.3 Hz) or, at 1-1.5 Hz, heartbeat.

    amplitude: () N; hz: () Hz.
    axis: 'x', 'y', 'z' (world axes) or a (3,) direction, not normalised (the force is the
    amplitude times it); t_on: () s, the onset; dtype: of the leaves (None: JAX's default).
    Returns the `ForceProfile` (world frame, N).
    """
    p = no_force(dtype)
    u = _direction(axis, p.constant.dtype)
    return dataclasses.replace(
        p,
        sine_amp=_times(amplitude, u),
        sine_hz=_leaf(hz, p.t_on.dtype),
        t_on=_leaf(t_on, p.t_on.dtype),
    )


def breathing_heartbeat(
    breathing_amp: ArrayLike,
    breathing_hz: ArrayLike,
    heartbeat_amp: ArrayLike,
    heartbeat_hz: ArrayLike,
    axis: str | ArrayLike = "x",
    t_on: ArrayLike = 0.0,
    dtype: DTypeLike | None = None,
) -> ForceProfile:
    """The sum of two sines from t_on, breathing and heartbeat, along one direction.

    breathing_amp: () N; breathing_hz: () Hz; heartbeat_amp: () N; heartbeat_hz: () Hz.
    axis: 'x', 'y', 'z' (world axes) or a (3,) direction, not normalised (the force is the
    amplitude times it); t_on: () s, the onset; dtype: of the leaves (None: JAX's default).
    Returns the `ForceProfile` (world frame, N).
    """
    p = sine(breathing_amp, breathing_hz, axis, t_on, dtype)
    u = _direction(axis, p.constant.dtype)
    return dataclasses.replace(
        p, sine2_amp=_times(heartbeat_amp, u), sine2_hz=_leaf(heartbeat_hz, p.t_on.dtype)
    )


def ramp(
    rate: ArrayLike,
    duration: ArrayLike,
    axis: str | ArrayLike = "x",
    t_on: ArrayLike = 0.0,
    dtype: DTypeLike | None = None,
) -> ForceProfile:
    """A force rising at `rate` from t_on for `duration`, then held.

    rate: () N/s; duration: () s.
    axis: 'x', 'y', 'z' (world axes) or a (3,) direction, not normalised (the force is the
    amplitude times it); t_on: () s, the onset; dtype: of the leaves (None: JAX's default).
    Returns the `ForceProfile` (world frame, N).
    """
    p = no_force(dtype)
    u = _direction(axis, p.constant.dtype)
    return dataclasses.replace(
        p,
        ramp_rate=_times(rate, u),
        ramp_duration=_leaf(duration, p.t_on.dtype),
        t_on=_leaf(t_on, p.t_on.dtype),
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrocarContact:
    """Spring-damper of the abdominal wall acting across the tool at the incision.

    The incision point moves with breathing and heartbeat, two sines:
    `p_inc(t) = p_inc0 + motion_amp sin(2 pi motion_hz t) + motion2_amp sin(2 pi motion2_hz t)`
    (world, m). The tissue pushes the tool toward the incision across the tool axis only (the tool
    slides freely along its axis): with `u` the unit tool axis and `P = I - u u^T`,
    `f = P (stiffness (p_inc - p_c) + damping (v_inc - v_c))` at the tool point p_c closest to
    p_inc. stiffness: () N/m (0 switches the contact off); damping: () N*s/m;
    p_inc0: (3,) m; motion_amp, motion2_amp: (3,) m; motion_hz, motion2_hz: () Hz. The second
    motion defaults to none (0.0: a contact built without it, as before it existed, keeps its
    one sine; scenarios give it (3,) and () leaves).
    """

    stiffness: jax.Array
    damping: jax.Array
    p_inc0: jax.Array
    motion_amp: jax.Array
    motion_hz: jax.Array
    motion2_amp: jax.Array = 0.0
    motion2_hz: jax.Array = 0.0

    def incision(self, t: ArrayLike) -> tuple[jax.Array, jax.Array]:
        """The true incision point at time t: () s.

        Returns (p_inc (3,) m, v_inc (3,) m/s), world frame."""
        w, w2 = 2.0 * jnp.pi * self.motion_hz, 2.0 * jnp.pi * self.motion2_hz
        return (
            self.p_inc0 + self.motion_amp * jnp.sin(w * t) + self.motion2_amp * jnp.sin(w2 * t),
            self.motion_amp * w * jnp.cos(w * t) + self.motion2_amp * w2 * jnp.cos(w2 * t),
        )


def no_contact(p_inc0: ArrayLike, dtype: DTypeLike | None = None) -> TrocarContact:
    """A switched-off contact (stiffness 0) whose incision rests at p_inc0: (3,) m, world.

    dtype: of the leaves (None: JAX's default float). Returns the `TrocarContact`.
    """
    dtype = dtype or jax.dtypes.canonicalize_dtype(float)
    z = jnp.zeros((), dtype)
    return TrocarContact(
        z, z, jnp.asarray(p_inc0, dtype), jnp.zeros(3, dtype), z, jnp.zeros(3, dtype), z
    )


def contact_force(
    contact: TrocarContact,
    t: ArrayLike,
    p6: ArrayLike,
    p7: ArrayLike,
    v6: ArrayLike,
    v7: ArrayLike,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Tissue force on the tool and where it acts.

    Args:
        contact: the `TrocarContact` (world frame).
        t: () s; p6, p7: (3,) m wrist point and tool tip (world); v6, v7: (3,) m/s their velocities
            (world).
    Returns:
        (f (3,) N world, p_c (3,) m the tool point at the incision, s () fraction along P6 -> P7).
    """
    p_inc, v_inc = contact.incision(t)
    axis = p7 - p6
    length2 = jnp.sum(axis * axis)
    s = jnp.sum((p_inc - p6) * axis) / length2
    p_c = p6 + s * axis
    v_c = v6 + s * (v7 - v6)
    u = axis / jnp.sqrt(length2)
    across = jnp.eye(3, dtype=p6.dtype) - u[:, None] * u[None, :]
    f = jnp.sum(
        across * (contact.stiffness * (p_inc - p_c) + contact.damping * (v_inc - v_c)), axis=-1
    )
    f = jnp.where(contact.stiffness > 0, f, jnp.zeros_like(f))  # stiffness 0: no contact
    return f, p_c, s


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TipContact:
    """Tissue at the tool tip: a point spring-damper on P7 whose anchor has its own motion.

    `anchor(t) = p_nominal + offset + motion_amp sin(2 pi motion_hz t)` (world, m), p_nominal the
    tip's position in the task's nominal pose (`nominal_tip`); for t >= t_on the tissue pulls the
    tip towards it, `f = stiffness (anchor - P7) + damping (v_anchor - v7)` (a press of f N on a
    surface `offset` above the tip). stiffness: () N/m (0: no tip contact); damping: () N*s/m;
    offset, motion_amp: (3,) m; motion_hz: () Hz; t_on: () s."""

    stiffness: jax.Array
    damping: jax.Array
    offset: jax.Array
    motion_amp: jax.Array
    motion_hz: jax.Array
    t_on: jax.Array


def nominal_tip(trocar: ArrayLike, lambda_d: ArrayLike, L: ArrayLike, gamma, psi) -> jax.Array:
    """(3,) m: the tip P7 where the RCM task puts it, `trocar - (1 - lambda_d) L dir(gamma, psi)`
    (`rcm_jax.core.rcm.p6_target` puts P6 at `trocar + lambda_d L dir`), in the frame of trocar
    (gamma the elevation and psi the azimuth about that frame's z, rad)."""
    return trocar - (1.0 - lambda_d) * L * shaft_direction(gamma, psi)


def tip_force(
    tip: TipContact, t: ArrayLike, p_nominal: ArrayLike, p7: ArrayLike, v7: ArrayLike
) -> jax.Array:
    """(3,) N world, the tissue's force on the tip P7 (3,) m moving at v7 (3,) m/s at t () s,
    with the anchor about p_nominal (3,) m (`TipContact`); zeros without tip contact or before
    its onset."""
    w = 2.0 * jnp.pi * tip.motion_hz
    anchor = p_nominal + tip.offset + tip.motion_amp * jnp.sin(w * t)
    v_anchor = tip.motion_amp * w * jnp.cos(w * t)
    f = tip.stiffness * (anchor - p7) + tip.damping * (v_anchor - v7)
    on = (tip.stiffness > 0) & (t >= tip.t_on)
    return jnp.where(on, f, jnp.zeros_like(f))

"""Generalized-momentum observer and force estimation (thesis chapter 4).

The residual `r = K0 (p - p_hat)` with `p = B(q) qd` and `p_hat' = tau - beta(q, qd) + r`
(eq. 4.10 in momentum-estimate form: no growing integrals, float32-safe) is a first-order filter
of the external joint torque, `r' = K0 (tau_ext - r)`. The discrete update
`p_hat += dt (tau - beta + r)` is stable for `K0_i dt < 2` and free of ringing for `K0_i dt < 1`.
Unlike the thesis code, `p_hat(0) = B(q0) qd0`, so a start in motion produces no false residual.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from rcm_jax.core import scalar as sk
from rcm_jax.core.dynamics import MomentumPass, crba, momentum_and_derivative
from rcm_jax.core.kinematics import Pass, tool_jacobians
from rcm_jax.core.params import ArmParams
from rcm_jax.core.small import mm, spd_solve
from rcm_jax.core.split import explained_torque


class ObserverState(NamedTuple):
    """State of the momentum observer (`observer_init`, `observer_update`).

    p_hat: (7,) N*m*s, estimate of the generalized momentum B(q) qd.
    r: (7,) N*m, residual = estimate of the external joint torque.
    """

    p_hat: jax.Array
    r: jax.Array


def check_observer_gain(K0: ArrayLike, dt: float, name: str = "K_0") -> None:
    """Raise ValueError naming `name` unless every K0_i dt lies in (0, 2) (concrete values
    only). K0: (7,) 1/s; dt: () s."""
    k = np.asarray(K0, dtype=np.float64) * float(dt)
    if np.any(~np.isfinite(k)) or np.any(k <= 0) or np.any(k >= 2):
        i = int(np.argmax((k <= 0) | (k >= 2) | ~np.isfinite(k)))
        raise ValueError(
            f"{name}[{i}] * dt = {k[i]:.4g}: the discrete momentum observer needs 0 < K0_i dt < 2 "
            "to be stable (and < 1 to be free of ringing)"
        )


def observer_init(params: ArmParams, q0: ArrayLike, qd0: ArrayLike) -> ObserverState:
    """The observer matched to the arm's start: p_hat(0) = B(q0) qd0, r(0) = 0.

    q0: (7,) rad; qd0: (7,) rad/s. Returns `ObserverState` (p_hat (7,) N*m*s, r (7,) N*m).
    """
    q0 = jnp.asarray(q0)
    return ObserverState(mm(crba(params, q0), qd0), jnp.zeros_like(q0))


def observer_update(
    params: ArmParams,
    K0: ArrayLike,
    state: ObserverState,
    q: ArrayLike,
    qd: ArrayLike,
    tau: ArrayLike,
    dt: ArrayLike,
    momentum: MomentumPass | None = None,
) -> ObserverState:
    """One sample of the observer (eq. 4.10 in momentum-estimate form).

    Args:
        params: the observer's arm model. state: `ObserverState` of the previous sample.
        K0: (7,) 1/s observer gains; q: (7,) rad, qd: (7,) rad/s measured; tau: (7,) N*m the
        commanded joint torque of this sample; dt: () s.
        momentum: `momentum_and_derivative(params, q, qd)` (B qd, Bdot qd, the bias torques
        and the kinematics pass at this sample) if the caller has it: a closed loop computes
        it once for its joint controller and the observer.
    Returns:
        the new `ObserverState`; its `r` (7,) N*m is the residual of this sample,
        `K0 (B qd - p_hat)`, and its `p_hat` (7,) N*m*s the momentum estimate for the next.
    """
    with jax.named_scope("momentum_observer"):
        m = momentum_and_derivative(params, q, qd) if momentum is None else momentum
        r = K0 * (m.p - state.p_hat)
        beta_q = m.n - m.p_dot  # eq. 4.10: beta = n - Bdot qd
        return ObserverState(state.p_hat + dt * (tau - beta_q + r), r)


FORCE_DAMPING_EPS = 8.0  # Tikhonov damping of the force estimate, in machine epsilons


def force_from_residual(J_c: ArrayLike, r: ArrayLike) -> jax.Array:
    """f_hat = pinv(J_c^T) r (eq. 4.7), in the frame of J_c (base in the closed loop).

    J_c: (k, 7) contact Jacobian, linear rows m/rad (angular rows rad/rad); r: (7,) N*m
    residual. Returns (k,): N for a point force (k = 3, the linear RCM Jacobian), or
    [N x3, N*m x3] for a wrench (k = 6, the geometric Jacobian of the RCM point: force and
    moment about it). Least squares through the normal equations, damped by
    `8 eps trace(J J^T) / k` (eps of the dtype): at a singular pose (q0 = 0, where J_c has rank
    1) the unobservable force directions come out as 0 instead of NaN; elsewhere the relative
    bias is about 8 eps / sigma_min^2 (1e-5 in float32, 2e-14 in x64 at the working poses).
    """
    A = mm(J_c, J_c.T)
    m = A.shape[0]
    mu2 = FORCE_DAMPING_EPS * jnp.finfo(A.dtype).eps * jnp.trace(A) / m
    return spd_solve(A + mu2 * jnp.eye(m, dtype=A.dtype), mm(J_c, r))


def _jacobian_rows(kin: Pass, lam: ArrayLike, wrench: bool):
    """(solve, torque, stack) of J_c at the RCM point for either implementation: solve(r) the
    damped `pinv(J_c^T) r`, torque(f) the joint torque `J_c^T f`, stack(f) as one array."""
    if isinstance(kin, sk.Chain):
        J6, J7 = sk.tool_jacobians(kin)
        rows = sk.rows_of(
            [sk.add(a, sk.scale(lam, sk.sub(b, a))) for a, b in zip(J6, J7, strict=True)]
        )
        if wrench:  # angular rows: the axes up to link 7
            rows = rows + sk.rows_of(sk.angular_jacobian(kin, 7))
        return (
            lambda x: _force_from_rows(rows, x),
            lambda f: tuple(sum(row[j] * f[k] for k, row in enumerate(rows)) for j in range(7)),
            jnp.stack,
        )
    jac = tool_jacobians(kin)
    J_c = jac.J6 + lam * (jac.J7 - jac.J6)
    if wrench:
        J_c = jnp.concatenate([J_c, kin.axes.T])
    return (lambda x: force_from_residual(J_c, x), lambda f: mm(J_c.T, f), lambda f: f)


def force_at_rcm(kin: Pass, lam: ArrayLike, r: ArrayLike, wrench: bool = False) -> jax.Array:
    """The estimate at the RCM point from a residual, base frame (eq. 4.7): f_hat (3,) N, the
    point force `pinv(J_c^T) r` with J_c = J6 + lam (J7 - J6) (eq. 3.6's linear part), or with
    `wrench` the 6-D [f (3,) N; moment about the RCM point (3,) N*m] through the geometric
    Jacobian of that point. kin: the kinematics pass at the measured q (either implementation);
    lam: () fraction; r: (7,) N*m (with a common scale error fitted: `r - beta D`,
    `scale_moments`)."""
    solve, _, stack = _jacobian_rows(kin, lam, wrench)
    return stack(solve(r))


def scale_moments(
    kin: Pass, lam: ArrayLike, r, D, z, split: bool = False
) -> tuple[jax.Array, jax.Array]:
    """(num, den), two () (N*m)^2: the moments whose ratio is the common scale error `beta` of
    the model in the residual r (7,) N*m.

    The arm's dynamics are linear in its inertial parameters, so an arm whose links are all
    `s` times the model's (mass, first moment, inertia) leaves `beta D`, `beta = 1 - s`, in r
    beside the external torque, D (7,) N*m the model's own torque `B qdd + C qd + g` low-passed
    as r is (`model_torque_update`). A force at the RCM point explains only what lies in the
    range of J_c^T; beta is read from the rest, `r_perp = r - J_c^T pinv(J_c^T) r` against
    `D_perp`, weighed by an instrument z (7,) N*m (the bias torques `C qd + g` at the
    measurement): `beta = z.r_perp / z.D_perp`. r and D share the encoder noise (both read the
    measured momentum); z does not, so low-passed moments give an unbiased beta, where a
    least-squares fit per sample is pulled towards 1 by the shared noise. The force is then
    `force_at_rcm(r - beta D)`. What it cannot remove: a mismatch that is not a common scale
    (one link's mass, a centre of mass moved), and a true force whose joint torque lies along
    D_perp's instrument.

    split: the estimate is two forces (`rcm_jax.core.split`): what they explain is removed
    instead (`explained_torque`), so that a tip force's moment, outside J_c^T's range, is not
    read as a scale error."""
    if split:
        tr, tD = explained_torque(kin, lam, r), explained_torque(kin, lam, D)
    else:
        solve, torque, _ = _jacobian_rows(kin, lam, False)
        tr, tD = torque(solve(r)), torque(solve(D))
    num = sum(z[j] * (r[j] - tr[j]) for j in range(7))
    den = sum(z[j] * (D[j] - tD[j]) for j in range(7))
    return num, den


def model_torque_update(
    params: ArmParams, K0: ArrayLike, state: ObserverState, momentum: MomentumPass, dt
) -> ObserverState:
    """One sample of the observer run with no commanded torque: its residual follows the
    model's own torque `D = B qdd + C qd + g` along the measured motion through the same
    K0 / (s + K0) as the residual of `observer_update` follows the external torque (the two
    share the momentum pass `momentum`). `scale_moments` reads it."""
    return observer_update(params, K0, state, None, None, jnp.zeros_like(state.r), dt, momentum)


def force_in_sensor_frame(
    R_base_7: ArrayLike, f_base: ArrayLike, p_rcm_base: ArrayLike, p_flange_base: ArrayLike
) -> tuple[jax.Array, jax.Array]:
    """Force and moment at the flange sensor (eq. 4.9), expressed in frame 7.

    R_base_7: (3, 3) rotation base <- frame 7; f_base: (3,) N at the RCM point, base frame;
    p_rcm_base, p_flange_base: (3,) m, base frame.
    Returns (f_7 (3,) N, m_7 (3,) N*m): the moment about the flange of a force at the RCM point.
    """
    m_base = jnp.cross(p_rcm_base - p_flange_base, f_base)
    return mm(R_base_7.T, f_base), mm(R_base_7.T, m_base)


def _force_from_rows(rows, r) -> tuple:
    """`force_from_residual` for J_c given as k rows of 7 scalars (`rcm_jax.core.scalar`): k
    scalars, the damped normal equations solved entry by entry."""
    G = sk.gram(rows)
    k = len(rows)
    trace = G[0][0]
    for a in range(1, k):
        trace = trace + G[a][a]
    mu2 = FORCE_DAMPING_EPS * jnp.finfo(jnp.result_type(trace)).eps * trace / k
    rhs = tuple(sum(row[j] * r[j] for j in range(7)) for row in rows)
    return sk.damped_solve(G, rhs, mu2)

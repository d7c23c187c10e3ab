"""The Remote Center of Motion: RCM point and Jacobian, penetration angle, the velocity control law.

Thesis chapter 3. The extended joint vector is `x = [q; lam]` (8,), `lam` in [0, 1] the fraction
of the tool P6 -> P7 above the trocar. All functions are for one arm, in the base frame (z up);
batch with `jax.vmap`. Gains are a pytree (`RCMGains`) so they can be vmapped and differentiated;
structural choices are a `ControlOptions`: hashable, and a pytree with no leaves, so it works as a
static argument of `jax.jit` and as an ordinary one (either way a new value compiles anew).

Two formulations of the law (`ControlOptions.formulation`): the thesis's world-frame law, and the
trocar-frame law beyond it (its rows: `rcm_jax.core.trocar`), with `singularity_measure` for
both. Over 400 lines because every branch on `ControlOptions` lives here, once.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike, DTypeLike

from rcm_jax.core import scalar as sk
from rcm_jax.core import trocar
from rcm_jax.core.kinematics import (
    Pass,
    ToolJacobians,
    kinematics_of,
    p6_p7_jacobians,
    tool_jacobians,
)
from rcm_jax.core.params import ArmParams, check_shape
from rcm_jax.core.small import mm, spd_solve


def rcm_point(p6: ArrayLike, p7: ArrayLike, lam: ArrayLike) -> jax.Array:
    """P_rcm = P6 + lam (P7 - P6) (eq. 3.5).

    p6, p7: (3,) m wrist point and tool tip (any one frame); lam: () fraction of P6 -> P7.
    Returns (3,) m in the frame of p6 and p7.
    """
    return p6 + lam * (p7 - p6)


def rcm_jacobian(
    p6: ArrayLike, p7: ArrayLike, J6: ArrayLike, J7: ArrayLike, lam: ArrayLike
) -> jax.Array:
    """J_RCM = [J6 + lam (J7 - J6), P7 - P6] (eq. 3.6), linear parts only.

    p6, p7: (3,) m; J6, J7: (3, 7) m/rad their linear Jacobians (the frame of p6, p7);
    lam: () fraction. Returns (3, 8): columns 0-6 m/rad, column 7 (d/dlam) m.
    """
    return jnp.concatenate([J6 + lam * (J7 - J6), (p7 - p6)[:, None]], axis=1)


def rcm_point_of(params: ArmParams, q: ArrayLike, lam: ArrayLike) -> jax.Array:
    """P_rcm at a configuration. q: (7,) rad; lam: () fraction. Returns (3,) m, base frame."""
    p6, p7, _, _ = p6_p7_jacobians(params, q)
    return rcm_point(p6, p7, lam)


def rcm_jacobian_of(params: ArmParams, q: ArrayLike, lam: ArrayLike) -> jax.Array:
    """J_RCM at a configuration (eq. 3.6). q: (7,) rad; lam: () fraction.

    Returns (3, 8), base frame: columns 0-6 m/rad, column 7 m.
    """
    p6, p7, J6, J7 = p6_p7_jacobians(params, q)
    return rcm_jacobian(p6, p7, J6, J7, lam)


def penetration_angle(p6: ArrayLike, p_rcm: ArrayLike) -> jax.Array:
    """gamma (eq. 3.13): the elevation of P6 above the RCM point.

    p6, p_rcm: (3,) m, one frame with z up (base or world). Returns () rad in (-pi/2, pi/2).
    """
    v = p6 - p_rcm
    horizontal = jnp.sqrt(v[0] ** 2 + v[1] ** 2 + 1e-30)  # NaN-safe gradient at 0
    return jnp.arctan2(v[2], horizontal)


def p6_target(
    p_trocar: ArrayLike,
    lambda_d: ArrayLike,
    tool_offset: ArrayLike,
    gamma: ArrayLike,
    psi: ArrayLike,
) -> jax.Array:
    """P6 target that sets the penetration angle (eq. 3.13).

    `P6_d = P_trocar + lambda_d * L * (cos g cos psi, cos g sin psi, sin g)`: P6 lies `lambda_d L`
    from the trocar, at elevation `gamma` and azimuth `psi` about the frame's z axis.

    p_trocar: (3,) m; lambda_d: () fraction; tool_offset: () m, L = |P7 - P6|;
    gamma: () rad; psi: () rad. Returns (3,) m in the frame of p_trocar.
    """
    return p_trocar + lambda_d * tool_offset * trocar.shaft_direction(gamma, psi)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RCMGains:
    """Gains of the RCM velocity control law; every field is a traced leaf.

    K_rcm: (3,) 1/s, RCM error gain (eq. 3.8). K_t: (3,) 1/s, P6 task gain (eq. 3.10).
    K_lambda: () 1/s, null-space lambda regulation (eq. 3.21).
    K_range: () 1/s, null-space joint-range centering, `w_q = -K_range dH/dq` (eq. 3.19).
    damping: () m, damping mu of damped least squares `J^T (J J^T + mu^2 I)^-1`.
    clamp: () per-component limit of `[qdot; lamdot]` (rad/s and 1/s); inf for none.
    lambda_margin: () width of the bands [0, m] and [1 - m, 1] in which the weight of lam in the
        weighted pseudo-inverse falls smoothly to zero (see `lambda_weight`).
    """

    K_rcm: jax.Array
    K_t: jax.Array
    K_lambda: jax.Array
    K_range: jax.Array
    damping: jax.Array
    clamp: jax.Array
    lambda_margin: jax.Array


def thesis_gains(dtype: DTypeLike | None = None, K_range: float = 0.0) -> RCMGains:
    """The gains of the thesis run (K_RCM = K_t = 0.5 1/s, K_lambda = 0.5 1/s, clamp 0.5).

    The thesis's joint-range term was never active (integer division `-(1/8)*q`), hence
    `K_range = 0` 1/s by default; pass a positive value to enable the real one. dtype: of the
    leaves (None: JAX's default float).
    """
    dtype = dtype or jax.dtypes.canonicalize_dtype(float)

    def f(x):
        return jnp.asarray(x, dtype)

    return RCMGains(
        K_rcm=f([0.5, 0.5, 0.5]),
        K_t=f([0.5, 0.5, 0.5]),
        K_lambda=f(0.5),
        K_range=f(K_range),
        damping=f(1e-3),
        clamp=f(0.5),
        lambda_margin=f(0.1),
    )


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[],
    meta_fields=["extended", "pinv", "weight_lambda", "formulation"],
)
@dataclasses.dataclass(frozen=True)
class ControlOptions:
    """Static structure of the control law: hashable and equal by value, and a pytree whose
    fields are all static metadata (no leaves). Pass it to a jitted function either as a static
    argument or as an ordinary one; a changed option compiles anew, an equal one does not.

    extended: use the extended task of eq. 3.10 (P6 target on top of the RCM) instead of eq. 3.8.
    pinv: 'dls' damped least squares (finite everywhere, also gradients at singularities) or
        'svd' the exact Moore-Penrose pseudo-inverse (gradients undefined where J is singular).
    weight_lambda: keep lam inside [0, 1] by a weighted pseudo-inverse whose weight on lam vanishes
        at the bounds (`lambda_weight`); False gives the thesis's unweighted law, under which lam
        leaves [0, 1] during the approach from q0 = 0.
    formulation: 'world' the thesis's law (the RCM point and P6 in the base frame, lam a control
        variable) or 'trocar' the tool described from a frame at the trocar (`trocar_task`).
    """

    extended: bool = True
    pinv: Literal["dls", "svd"] = "dls"
    weight_lambda: bool = True
    formulation: Literal["world", "trocar"] = "world"

    def __post_init__(self):
        if self.pinv not in ("dls", "svd"):
            raise ValueError(f"ControlOptions.pinv: expected 'dls' or 'svd', got {self.pinv!r}")
        if self.formulation not in ("world", "trocar"):
            raise ValueError(
                "ControlOptions.formulation: expected 'world' or 'trocar', "
                f"got {self.formulation!r}"
            )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RCMTarget:
    """Task references, base frame: p_trocar (3,) m, lambda_d (), gamma_d () rad, psi_d () rad."""

    p_trocar: jax.Array
    lambda_d: jax.Array
    gamma_d: jax.Array
    psi_d: jax.Array


def scheduled_value(times: ArrayLike, values: ArrayLike, t: ArrayLike) -> jax.Array:
    """A piecewise-constant schedule at time t: `values[k]` for `times[k] <= t < times[k+1]`;
    the last value holds after the end.

    times: (K,) s ascending, times[0] = 0; values: (K,) any unit; t: () s. Returns () of values.
    """
    k = jnp.searchsorted(times, t, side="right") - 1
    return values[jnp.clip(k, 0, values.shape[0] - 1)]


class RCMInfo(NamedTuple):
    """What the control law saw, base frame (the second result of `rcm_control`).

    e_rcm: (3,) m, P_trocar - P_rcm. e_t: (3,) m, t_d - P6. p_rcm: (3,) m, the RCM point.
    p6: (3,) m, the wrist point. gamma: () rad, penetration angle (eq. 3.13).
    """

    e_rcm: jax.Array
    e_t: jax.Array
    p_rcm: jax.Array
    p6: jax.Array
    gamma: jax.Array


def pinv_dls(J: ArrayLike, damping: ArrayLike, weights: ArrayLike | None = None) -> jax.Array:
    """Damped least-squares inverse `W J^T (J W J^T + mu^2 I)^-1`.

    J: (k, n) any unit; damping: () mu, in the unit of J's singular values (metres in the RCM
    law); weights: (n,) dimensionless diagonal of W (None for the identity); a zero weight
    freezes that coordinate. Returns (n, k), the inverse unit of J.
    """
    m = J.shape[0]
    JW = J if weights is None else J * weights
    A = mm(JW, J.T) + damping**2 * jnp.eye(m, dtype=J.dtype)
    return spd_solve(A, JW).T  # A symmetric: (A^-1 J W)^T = W J^T A^-1


def pinv_exact(J: ArrayLike, weights: ArrayLike | None = None) -> jax.Array:
    """Moore-Penrose pseudo-inverse by SVD; weighted `W^1/2 (J W^1/2)^+` if weights.

    J: (k, n) any unit; weights: (n,) dimensionless diagonal of W, or None. Returns (n, k).
    """
    if weights is None:
        return jnp.linalg.pinv(J)
    # NaN-safe sqrt: a zero weight (lam at a bound) must not give an infinite derivative
    positive = weights > 0
    s = jnp.where(positive, jnp.sqrt(jnp.where(positive, weights, 1.0)), 0.0)
    return s[:, None] * jnp.linalg.pinv(J * s)


def lambda_weight(lam: ArrayLike, margin: ArrayLike) -> jax.Array:
    """Weight of lam in the pseudo-inverse: 1 inside [m, 1 - m], falling as a smoothstep to 0 at
    lam = 0 and lam = 1 (0 outside). With it, the primary task moves lam ever less near a bound
    and the joints take over, while the null-space lambda task (eq. 3.21) still acts on lam, so
    lam cannot cross a bound that lambda_d lies inside (continuous time).

    lam: () fraction; margin: () fraction, the width m of the bands. Returns () in [0, 1].
    """

    def smoothstep(x):
        x = jnp.clip(x, 0.0, 1.0)
        return x * x * (3.0 - 2.0 * x)

    return smoothstep(lam / margin) * smoothstep((1.0 - lam) / margin)


def joint_range_gradient(q: ArrayLike, q_min: ArrayLike, q_max: ArrayLike) -> jax.Array:
    """dH/dq of H = 1/(2N) sum ((q_i - qbar_i)/(qM_i - qm_i))^2 (eq. 3.19).

    The thesis's eq. 3.20 drops the square of the range and assumes qbar = 0; its C++ computed
    `-(1/8)*q` in integer arithmetic, i.e. zero. This is the true gradient.

    q, q_min, q_max: (N,) rad (N = 7 for the arm). Returns (N,) 1/rad.
    """
    n = q.shape[0]
    span = q_max - q_min
    return (q - 0.5 * (q_max + q_min)) / (n * span**2)


def joint_range_cost(q: ArrayLike, q_min: ArrayLike, q_max: ArrayLike) -> jax.Array:
    """H_range(q) of eq. 3.19, 0 at mid-range.

    q, q_min, q_max: (N,) rad (N = 7 for the arm). Returns () dimensionless.
    """
    n = q.shape[0]
    return 0.5 / n * jnp.sum(((q - 0.5 * (q_max + q_min)) / (q_max - q_min)) ** 2)


def rcm_control(
    params: ArmParams,
    gains: RCMGains,
    q: ArrayLike,
    lam: ArrayLike,
    target: RCMTarget,
    options: ControlOptions = ControlOptions(),
    kin: Pass | None = None,
) -> tuple[jax.Array, RCMInfo]:
    """The RCM velocity control law, eq. 3.8 or the extended eq. 3.10.

    `[qdot; lamdot] = J^+ K e + (I - J^+ J) w`, with the convergent error sign
    `e = [t_d - P6; P_trocar - P_rcm]` (the thesis's eq. 3.11 sign `P_rcm - P_trocar` diverges) and
    the null-space input `w = [-K_range dH/dq; K_lambda (lambda_d - lam)]` (eq. 3.19-3.21).
    With `options.weight_lambda`, `J^+` is the weighted inverse `W J^T (J W J^T)^-1` and the
    projector `I - J^+ J` still annihilates the task (J (I - J^+ J) = 0 for any W).

    Args:
        params: the controller's arm model. gains: `RCMGains`.
        q: (7,) rad; lam: () fraction of the tool above the trocar.
        target: `RCMTarget`, base frame. options: `ControlOptions` (static structure).
        kin: the kinematics pass at q, if the caller has it (a scalar pass runs the law's
            scalar formulas, `rcm_jax.core.scalar.rcm_law`).
    Returns:
        (xdot (8,) [rad/s x7, 1/s], `RCMInfo` with `e_rcm` (3,) m, `e_t` (3,) m, `p_rcm` (3,) m,
        `p6` (3,) m, `gamma` () rad).
    """
    q = check_shape("q", q, (7,))
    lam = check_shape("lam", lam, ())
    if options.formulation == "trocar":  # written once, on arrays, for either pass
        tool = tool_jacobians(kinematics_of(params, q, kin))
        return _rcm_control_trocar(params, gains, tool, q, lam, target, options)
    if isinstance(kin, sk.Chain):
        return _rcm_control_scalar(params, gains, kin, q, lam, target, options)
    with jax.named_scope("rcm_control"):
        p6, p7, J6, J7 = tool_jacobians(kinematics_of(params, q, kin))
        p_rcm = rcm_point(p6, p7, lam)
        J_rcm = rcm_jacobian(p6, p7, J6, J7, lam)
        e_rcm = target.p_trocar - p_rcm
        t_d = p6_target(
            target.p_trocar, target.lambda_d, params.tool_offset, target.gamma_d, target.psi_d
        )
        e_t = t_d - p6
        if options.extended:
            J_t = jnp.concatenate([J6, jnp.zeros((3, 1), J6.dtype)], axis=1)  # eq. 3.14-3.15
            J = jnp.concatenate([J_t, J_rcm], axis=0)  # eq. 3.12, (6, 8)
            Ke = jnp.concatenate([gains.K_t * e_t, gains.K_rcm * e_rcm])
        else:
            J = J_rcm
            Ke = gains.K_rcm * e_rcm
        weights = None
        if options.weight_lambda:
            one = jnp.ones(7, J.dtype)
            weights = jnp.concatenate([one, lambda_weight(lam, gains.lambda_margin)[None]])
        if options.pinv == "dls":
            Jp = pinv_dls(J, gains.damping, weights)
        else:
            Jp = pinv_exact(J, weights)
        w = jnp.concatenate(
            [
                -gains.K_range * joint_range_gradient(q, params.q_min, params.q_max),
                (gains.K_lambda * (target.lambda_d - lam))[None],
            ]
        )
        xdot = mm(Jp, Ke) + w - mm(Jp, mm(J, w))  # (I - J^+ J) w without forming the 8x8 projector
        xdot = jnp.clip(xdot, -gains.clamp, gains.clamp)
        info = RCMInfo(e_rcm, e_t, p_rcm, p6, penetration_angle(p6, p_rcm))
        return xdot, info


def _rcm_control_scalar(params: ArmParams, gains: RCMGains, ch: sk.Chain, q, lam, target, options):
    """`rcm_control` on a scalar pass (`rcm_jax.core.scalar`): the same law with every entry of
    the Jacobians a scalar and the damped least-squares system solved entry by entry."""
    J6, J7 = sk.tool_jacobians(ch)
    p6, p7 = ch.p6, ch.p7
    d = sk.sub(p7, p6)
    p_rcm = sk.add(p6, sk.scale(lam, d))
    J_rcm = [sk.add(J6[j], sk.scale(lam, sk.sub(J7[j], J6[j]))) for j in range(7)] + [d]  # eq. 3.6
    e_rcm = sk.sub(sk.vec(target.p_trocar), p_rcm)
    t_d = p6_target(
        target.p_trocar, target.lambda_d, params.tool_offset, target.gamma_d, target.psi_d
    )
    e_t = sk.sub(sk.vec(t_d), p6)
    zero = 0.0 * lam
    if options.extended:  # eq. 3.12: [J_t; J_rcm], J_t = [J6, 0]
        rows = sk.rows_of(list(J6) + [(zero, zero, zero)]) + sk.rows_of(J_rcm)
        Ke = tuple(gains.K_t[k] * e_t[k] for k in range(3)) + tuple(
            gains.K_rcm[k] * e_rcm[k] for k in range(3)
        )
    else:
        rows = sk.rows_of(J_rcm)
        Ke = tuple(gains.K_rcm[k] * e_rcm[k] for k in range(3))
    jr = joint_range_gradient(q, params.q_min, params.q_max)
    w = tuple(-gains.K_range * jr[i] for i in range(7)) + (
        gains.K_lambda * (target.lambda_d - lam),
    )
    weights = None
    if options.weight_lambda:
        weights = (1.0,) * 7 + (lambda_weight(lam, gains.lambda_margin),)
    if options.pinv == "dls":
        # xdot = W J^T (J W J^T + mu^2 I)^-1 (Ke - J w) + w, i.e. J^+ Ke + (I - J^+ J) w
        Jw = tuple(sum(r[j] * w[j] for j in range(8)) for r in rows)
        y = sk.damped_solve(
            sk.gram(rows, weights),
            tuple(a - b for a, b in zip(Ke, Jw, strict=True)),
            gains.damping**2,
        )
        xdot = [sum(rows[k][j] * y[k] for k in range(len(rows))) for j in range(8)]
        if weights is not None:
            xdot[7] = weights[7] * xdot[7]
        xdot = jnp.stack([xdot[j] + w[j] for j in range(8)])
    else:
        J = jnp.stack([jnp.stack(r) for r in rows])
        wv = None if weights is None else jnp.stack([jnp.ones_like(lam)] * 7 + [weights[7]])
        Jp = pinv_exact(J, wv)
        wa = jnp.stack(w)
        xdot = Jp @ (jnp.stack(Ke) - J @ wa) + wa
    xdot = jnp.clip(xdot, -gains.clamp, gains.clamp)
    p6a, p_rcma = sk.stack3(p6), sk.stack3(p_rcm)
    info = RCMInfo(sk.stack3(e_rcm), sk.stack3(e_t), p_rcma, p6a, penetration_angle(p6a, p_rcma))
    return xdot, info


def _rcm_control_trocar(
    params: ArmParams,
    gains: RCMGains,
    tool: ToolJacobians,
    q,
    lam,
    target: RCMTarget,
    options: ControlOptions,
):
    """`rcm_control` with `options.formulation = 'trocar'` (`rcm_jax.core.trocar`). K_rcm[:2] weighs
    the RCM rows, K_t[:2] the angle rows, K_t[2] the depth and K_rcm[2] the tracking of lam;
    without `options.extended` only the RCM rows are a task. `weight_lambda` does not apply
    (lam is not a variable of this law)."""
    with jax.named_scope("rcm_control_trocar"):
        err, J_all, s = trocar.trocar_rows(params, tool, target)
        K = jnp.concatenate([gains.K_rcm[:2], gains.K_t[:2], gains.K_t[2:]])
        Ke = K * err
        J = J_all if options.extended else J_all[:2]
        Ke = Ke if options.extended else Ke[:2]
        # damping mu^2 + |e|^2 with e the RCM rows' offset (after Sugihara's Levenberg-Marquardt
        # damping): far from the trocar (the approach from a stretched arm) the step shortens
        # instead of following a near-singular direction; on the trocar it is the world law's mu
        mu = jnp.sqrt(gains.damping**2 + jnp.sum(err[:2] * err[:2]))
        Jp = pinv_dls(J, mu) if options.pinv == "dls" else pinv_exact(J)
        w = -gains.K_range * joint_range_gradient(q, params.q_min, params.q_max)
        qdot = mm(Jp, Ke) + w - mm(Jp, mm(J, w))
        L = params.tool_offset
        s_dot = jnp.dot(J_all[4], qdot)
        lam_dot = s_dot / L + gains.K_rcm[2] * (s / L - lam)
        xdot = jnp.clip(jnp.concatenate([qdot, lam_dot[None]]), -gains.clamp, gains.clamp)
        p_rcm = tool.p6 + lam * (tool.p7 - tool.p6)
        e_t = p6_target(target.p_trocar, target.lambda_d, L, target.gamma_d, target.psi_d) - tool.p6
        info = RCMInfo(
            target.p_trocar - p_rcm, e_t, p_rcm, tool.p6, penetration_angle(tool.p6, p_rcm)
        )
        return xdot, info


def singularity_measure(
    params: ArmParams,
    gains: RCMGains,
    tool: ToolJacobians,
    lam: ArrayLike,
    target: RCMTarget,
    options: ControlOptions = ControlOptions(),
) -> jax.Array:
    """() m/rad: how far the law's task is from an algorithmic singularity at a posture, the
    smallest singular value of its task rows restricted to the null space of its RCM rows (what
    the task can still do while the RCM holds); 0 at a singularity (where each law loses rank:
    `rcm_jax.core.trocar`). Without `options.extended` (no task beside the RCM) the smallest
    singular value of the RCM rows.

    world: RCM rows `[J6 + lam (J7 - J6), d]` (3, 8), task rows `[J6, 0]`, both with lam's
    column scaled by sqrt(`lambda_weight`) under `weight_lambda`, as the law's inverse sees them.
    trocar: the RCM rows and the angle and depth rows of `rcm_jax.core.trocar.trocar_rows`.

    tool: the pass's `ToolJacobians` (`rcm_jax.core.kinematics.tool_jacobians`), or a scalar
    kinematics pass (`rcm_jax.core.scalar.Chain`: the world law's measure by the scalar formulas,
    as the batch-last rollout evaluates it); lam: (); target: `RCMTarget` (the trocar law's rows
    depend on it)."""
    if isinstance(tool, sk.Chain):
        if options.formulation != "trocar":
            return _world_measure_scalar(gains, tool, lam, options)
        tool = tool_jacobians(tool)
    if options.formulation == "trocar":
        _, J, _ = trocar.trocar_rows(params, tool, target)
        C, T = J[:2], J[2:]
    else:
        C = rcm_jacobian(tool.p6, tool.p7, tool.J6, tool.J7, lam)
        T = jnp.concatenate([tool.J6, jnp.zeros((3, 1), tool.J6.dtype)], axis=1)
        if options.weight_lambda:
            sw = jnp.sqrt(lambda_weight(lam, gains.lambda_margin))
            col = jnp.concatenate([jnp.ones(7, C.dtype), sw[None]])
            C, T = C * col, T * col
    if not options.extended:
        return trocar.sigma_min(mm(C, C.T))
    return trocar.restricted_sigma_min(C, T)


def _world_measure_scalar(gains: RCMGains, ch: sk.Chain, lam, options: ControlOptions):
    """`singularity_measure` of the world law from a scalar pass, entry by entry: the Gram
    matrices as sums of products (`rcm_jax.core.scalar.gram`), the 3 x 3 solve by the adjugate
    and the eigenvalue in closed form (`rcm_jax.core.trocar.smallest_eigenvalue3`), so that it
    is elementwise arithmetic that fuses into the batch-last rollout's few loops; written on
    arrays it added some hundred small kernels to each logged step and cost the fast path 10-20 %
    of its throughput at 1024 members (`results/bench/trocar_split_cost_cpu.md`)."""
    J6, J7 = sk.tool_jacobians(ch)
    d = sk.sub(ch.p7, ch.p6)
    C = sk.rows_of([sk.add(a, sk.scale(lam, sk.sub(b, a))) for a, b in zip(J6, J7, strict=True)])
    C = tuple(row + (d[i],) for i, row in enumerate(C))
    weights = None
    if options.weight_lambda:
        one = jnp.ones_like(lam)
        weights = (one,) * 7 + (lambda_weight(lam, gains.lambda_margin),)
    A = sk.gram(C, weights)
    if not options.extended:
        return trocar.sigma_min3(A)
    T = sk.rows_of(J6)  # its lam column is zero, so the weights do not reach it
    X = [[sum(x * y for x, y in zip(t, c[:7], strict=True)) for c in C] for t in T]  # T C^T
    S = trocar.schur3(A, sk.gram(T), X)
    return trocar.sigma_min3(S)

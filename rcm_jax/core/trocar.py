"""The rows of the RCM law described from a frame at the trocar, and the linear algebra of the
measure of algorithmic singularity; the law and the measure are `rcm_jax.core.rcm.rcm_control`
(`ControlOptions.formulation`) and `rcm_jax.core.rcm.singularity_measure`.

Beyond the thesis. Its law (`rcm_jax.core.rcm.rcm_control`, formulation 'world') describes the
RCM point and the wrist point P6 in the base frame and adds lam, the RCM point's fraction of the
shaft, as an eighth variable: the task `[P6; P_rcm]` (6 rows) over `[q; lam]` (8 columns). Marinho,
Harada and Mitsuishi (Comparison of remote center-of-motion generation algorithms, IEEE/SICE
SII 2017, pp. 668-673) divide such laws into this world-frame group and a trocar-frame group,
which describe the tool from the trocar, and report that on one simulated trajectory the
world-frame laws met algorithmic singularities (the task Jacobian loses rank, the arm's does not)
where the trocar-frame ones did not. The thesis notes it has not addressed them.

The trocar-frame law here (formulation 'trocar') describes the shaft from the trocar frame T of
the task's own references: its z axis z_T is the desired shaft direction (from P6 down through
the trocar, `-direction(gamma_d, psi_d)`), x_T and y_T the directions of increasing elevation
and azimuth (`trocar_frame`). With u the shaft's unit direction, n = P_trocar - P6, s = u . n the
depth of the trocar's foot on the shaft below P6, and (b1, b2) = R (x_T, y_T) the frame's x and y
carried onto the shaft by the shortest rotation R from z_T to u (so b1, b2 are normal to the
shaft, and equal x_T, y_T at the desired direction), the task is five rows (`trocar_rows`):

- the RCM constraint, 2 rows: the velocity of the shaft's point at the trocar's foot, on b1 and
  b2, `b . J_foot qdot = K_rcm b . e`, e = n - s u the trocar's offset from the shaft;
- the penetration angle and azimuth, 2 rows: the shaft's angular velocity, in metres at the
  tool's length L, `b . (u x L udot) = K_t L b . phi`, phi the rotation vector from u to z_T;
- the insertion, 1 row: `sdot = K_t[2] (lambda_d L - s)` (the thesis's lambda schedule).

J_foot = J6 + (s / L)(J7 - J6) and udot = (J7 - J6) qdot / L, so the rows are built from the
same P6 and P7 Jacobians as the world law. The law has the thesis's structure on them:
`qdot = J^+ K e + (I - J^+ J) w` with the same damped (or exact) pseudo-inverse, the same
joint-range input w in the null space and the same clamp. lam is not a control variable here:
it is read from the posture as s / L, the RCM point's fraction of the shaft, and tracked as
`lamdot = sdot / L + K_rcm[2] (s / L - lam)`, so that the rest of the loop (the force estimate's
point, the logged RCM point) reads it as before.

Where the laws lose rank (`singularity_measure`, the smallest singular value of the task rows
restricted to the null space of the RCM constraint's rows, in m/rad):
- world: at lam = 0 the RCM point is P6, so the RCM rows `[J6, d]` and the task rows `[J6, 0]`
  share their joint columns and the task keeps one direction (rank 1 of 3): P6 cannot move
  without moving the RCM point. With `weight_lambda` the weight on lam also vanishes at lam = 0
  and lam = 1, and the measure falls to zero at both bounds (at lam = 1 through the weight alone).
- trocar: the five rows are the shaft's five motions (its two lateral translations at the
  trocar, its two tilts, its slide), so they lose rank only where the arm's Jacobian does, at
  any s, P6 or the tip at the trocar included, where the world law is singular. The frame
  (b1, b2) is undefined only with the shaft exactly opposite its desired direction (u = -z_T),
  and lam, read as s / L, leaves [0, 1] when the trocar lies beyond either end of the tool.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from rcm_jax.core.kinematics import ToolJacobians
from rcm_jax.core.params import ArmParams
from rcm_jax.core.small import mm, spd_solve


def shaft_direction(gamma: ArrayLike, psi: ArrayLike) -> jax.Array:
    """(3,) the unit vector from the trocar towards P6 at elevation gamma and azimuth psi (rad)
    about the references' z axis, `(cos g cos psi, cos g sin psi, sin g)` (eq. 3.13): the one
    place the task's direction is written (`rcm_jax.core.rcm.p6_target`, `trocar_frame`,
    `rcm_jax.core.profiles.nominal_tip`)."""
    cg = jnp.cos(gamma)
    return jnp.stack([cg * jnp.cos(psi), cg * jnp.sin(psi), jnp.sin(gamma)])


def trocar_frame(gamma: ArrayLike, psi: ArrayLike) -> jax.Array:
    """(3, 3) rotation whose columns are the trocar frame's axes in the frame of the references:
    x_T the direction of increasing elevation, y_T of increasing azimuth, z_T = -(cos g cos psi,
    cos g sin psi, sin g) the desired shaft direction (`rcm_jax.core.rcm.p6_target` puts P6 at
    -lambda_d L z_T from the trocar). Smooth in (gamma, psi) everywhere, a vertical shaft too.

    gamma, psi: () rad. Returns (3, 3), columns (x_T, y_T, z_T)."""
    cg, sg, cp, sp = jnp.cos(gamma), jnp.sin(gamma), jnp.cos(psi), jnp.sin(psi)
    x = jnp.stack([-sg * cp, -sg * sp, cg])
    y = jnp.stack([-sp, cp, jnp.zeros_like(sp)])
    z = -shaft_direction(gamma, psi)
    return jnp.stack([x, y, z], axis=1)


def _transported(frame: jax.Array, u: jax.Array) -> jax.Array:
    """(3, 2): x_T, y_T of `frame` turned by the shortest rotation from z_T onto the unit vector
    u (Rodrigues, `R = I + [v]x + [v]x^2 / (1 + c)`, v = z_T x u, c = z_T . u)."""
    z = frame[:, 2]
    v = jnp.cross(z, u)
    c = jnp.dot(z, u)
    vx = _skew(v)
    R = jnp.eye(3, dtype=u.dtype) + vx + mm(vx, vx) / jnp.maximum(1.0 + c, 1e-12)
    return mm(R, frame[:, :2])


def _skew(v: jax.Array) -> jax.Array:
    zero = jnp.zeros_like(v[0])
    return jnp.stack(
        [
            jnp.stack([zero, -v[2], v[1]]),
            jnp.stack([v[2], zero, -v[0]]),
            jnp.stack([-v[1], v[0], zero]),
        ]
    )


def trocar_rows(params: ArmParams, tool: ToolJacobians, target):
    """(err (5,) m, J (5, 7) m/rad, s () m): the trocar law's five rows at the pass's P6 and P7
    (module docstring): the RCM constraint's offset e and the tilt L phi on b1, b2, and the depth's
    error lambda_d L - s; their Jacobian; the depth s of the trocar's foot below P6."""
    frame = trocar_frame(target.gamma_d, target.psi_d)
    d = tool.p7 - tool.p6
    L = jnp.sqrt(jnp.sum(d * d))
    u = d / L
    n = target.p_trocar - tool.p6
    s = jnp.dot(u, n)
    e = n - s * u
    dJ = tool.J7 - tool.J6
    J_foot = tool.J6 + (s / L) * dJ
    b = _transported(frame, u).T  # (2, 3)
    # rotation vector from u to z_T; its norm's floor keeps u = z_T's gradient finite
    uz = jnp.cross(u, frame[:, 2])
    sin = jnp.sqrt(jnp.sum(uz * uz) + 1e-30)
    phi = jnp.arctan2(sin, jnp.dot(u, frame[:, 2])) * uz / sin
    err = jnp.concatenate(
        [mm(b, e), L * mm(b, phi), (target.lambda_d * params.tool_offset - s)[None]]
    )
    J = jnp.concatenate(
        [mm(b, J_foot), mm(b, mm(_skew(u), dJ)), (mm(n, dJ) / L - mm(u, tool.J6))[None]]
    )
    return err, J, s


def smallest_eigenvalue(M: jax.Array) -> jax.Array:
    """() the smallest eigenvalue of a symmetric 2x2 or 3x3 M, in closed form (3x3: the
    trigonometric solution of the characteristic cubic, O. K. Smith, Comm. ACM 4(4), 1961), so
    that the logged measure adds no LAPACK call to a rollout's program."""
    if M.shape == (2, 2):
        m, d = 0.5 * (M[0, 0] + M[1, 1]), 0.5 * (M[0, 0] - M[1, 1])
        return m - jnp.sqrt(d * d + M[0, 1] ** 2 + 1e-60)
    q = jnp.trace(M) / 3.0
    p1 = M[0, 1] ** 2 + M[0, 2] ** 2 + M[1, 2] ** 2
    p2 = (M[0, 0] - q) ** 2 + (M[1, 1] - q) ** 2 + (M[2, 2] - q) ** 2 + 2.0 * p1
    p = jnp.sqrt(p2 / 6.0 + 1e-60)
    B = (M - q * jnp.eye(3, dtype=M.dtype)) / p
    r = jnp.clip(jnp.linalg.det(B) / 2.0, -1.0 + 1e-12, 1.0 - 1e-12)
    return q + 2.0 * p * jnp.cos(jnp.arccos(r) / 3.0 + 2.0 * jnp.pi / 3.0)


def sigma_min(M: jax.Array) -> jax.Array:
    """() the smallest singular value of a matrix A from its Gram matrix M = A A^T (2x2, 3x3)."""
    return jnp.sqrt(jnp.maximum(smallest_eigenvalue(0.5 * (M + M.T)), 0.0) + 1e-30)


def restricted_sigma_min(C: jax.Array, T: jax.Array) -> jax.Array:
    """() the smallest singular value of T (k, n) on the null space of C (m, n), k <= 3: the
    square root of the smallest eigenvalue of `T T^T - T C^T (C C^T)^-1 C T^T` (C of full row
    rank; a floor of 1e-14 tr(C C^T) keeps the solve finite where it is not)."""
    CCt = mm(C, C.T)
    A = CCt + (1e-30 + 1e-14 * jnp.trace(CCt)) * jnp.eye(C.shape[0], dtype=C.dtype)
    TC = mm(T, C.T)
    return sigma_min(mm(T, T.T) - mm(TC, spd_solve(A, TC.T)))


def schur3(A, B, X) -> tuple:
    """`B - X A^-1 X^T` for 3 x 3 nested sequences (rows of scalars: A, B symmetric, A positive
    definite), entry by entry by the adjugate of A, with `restricted_sigma_min`'s floor on A:
    the Schur complement whose smallest eigenvalue `restricted_sigma_min` reads, in elementwise
    arithmetic for the scalar kernels."""
    floor = 1e-30 + 1e-14 * (A[0][0] + A[1][1] + A[2][2])
    a, b, c = A[0][0] + floor, A[0][1], A[0][2]
    d, e, f = A[1][1] + floor, A[1][2], A[2][2] + floor
    adj = ((d * f - e * e, c * e - b * f, b * e - c * d),)
    adj += ((adj[0][1], a * f - c * c, b * c - a * e),)
    adj += ((adj[0][2], adj[1][2], a * d - b * b),)
    det = a * adj[0][0] + b * adj[0][1] + c * adj[0][2]
    Y = [[sum(X[i][k] * adj[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    return tuple(
        tuple(B[i][j] - sum(Y[i][k] * X[j][k] for k in range(3)) / det for j in range(3))
        for i in range(3)
    )


def sigma_min3(M) -> jax.Array:
    """`sigma_min` of a 3 x 3 Gram matrix given as rows of scalars (`smallest_eigenvalue3`)."""
    return jnp.sqrt(jnp.maximum(smallest_eigenvalue3(M), 0.0) + 1e-30)


def smallest_eigenvalue3(M) -> jax.Array:
    """`smallest_eigenvalue` of a symmetric 3 x 3 given as rows of scalars (its upper triangle
    read), in elementwise arithmetic."""
    q = (M[0][0] + M[1][1] + M[2][2]) / 3.0
    p1 = M[0][1] ** 2 + M[0][2] ** 2 + M[1][2] ** 2
    a, d, f = M[0][0] - q, M[1][1] - q, M[2][2] - q
    p = jnp.sqrt(((a * a + d * d + f * f) + 2.0 * p1) / 6.0 + 1e-60)
    b, c, e = M[0][1], M[0][2], M[1][2]
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    r = jnp.clip(det / (2.0 * p**3), -1.0 + 1e-12, 1.0 - 1e-12)
    return q + 2.0 * p * jnp.cos(jnp.arccos(r) / 3.0 + 2.0 * jnp.pi / 3.0)

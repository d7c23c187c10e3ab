"""Two-point force estimation: the observer's residual split into the incision's lateral force
and the tool-tip force (beyond the thesis, which estimates one force at the RCM point).

A force f_c at the incision point p_c (the RCM point, P6 + lam (P7 - P6)) and a force f_t at the
tip P7, both on link 7, give the joint torque `J_c^T f_c + J_t^T f_t` (J_c, J_t the points'
linear Jacobians, 3 x 7). Both points lie on the shaft, of unit axis u: a force along u has the
same joint torque at either point (`J_c^T u = J_t^T u`), so only the axial sum is identifiable,
and the lateral parts are told apart by the moment they make about the other point, over the
lever `|P7 - p_c| = (1 - lam) L`. The unknowns are five: f_c on two directions b1, b2 normal to
the shaft (2), f_t on them (2) and the axial sum (1), against the seven joint torques, whose
range is the rank-6 wrench of link 7. The axial sum is assigned to the tip: the abdominal wall
acts across the shaft (the tool slides in the port, `rcm_jax.core.profiles.TrocarContact`), so a
force along the shaft is the tip's.

`split_forces` solves the weighted least squares `min |W^1/2 (A x - r)|^2 + mu^2 |x_tip_lateral|^2`,
A = [J_c^T b1, J_c^T b2, J_t^T b1, J_t^T b2, J_t^T u] (7 x 5). Its `identifiability` (in
[0, 1]: how far the tip's lateral columns stand from the span of the others, relative to their
size) falls with the lever; mu is zero while it is above `IDENT_MIN` (the split is then exact,
its noise amplified at most 1 / IDENT_MIN times), and grows as it falls below, so that where
the lever vanishes (the tip at the incision, lam -> 1) the tip's lateral part goes to zero and
the lateral force is the incision's, as the single-point estimate gives.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from rcm_jax.core.kinematics import Pass, tool_jacobians
from rcm_jax.core.small import mm, spd_solve
from rcm_jax.core.trocar import restricted_sigma_min

IDENT_MIN = 0.01  # below this identifiability the tip's lateral part is damped (`split_forces`)


class Split(NamedTuple):
    """The two forces from one residual, in the frame of the pass (base in the closed loop).

    f_incision: (3,) N, the lateral force at the incision point; f_tip: (3,) N at the tip P7
    (the lateral part and the axial sum); identifiability: () in [0, 1] (`identifiability`; 0:
    the tip at the incision, the two not told apart)."""

    f_incision: jax.Array
    f_tip: jax.Array
    identifiability: jax.Array


def shaft_normals(u: jax.Array) -> jax.Array:
    """(2, 3): two unit vectors normal to the unit axis u and to each other, from the world axis
    least aligned with u (the split does not depend on which pair is used)."""
    k = jnp.argmin(jnp.abs(u))
    e = jax.nn.one_hot(k, 3, dtype=u.dtype)
    b1 = jnp.cross(u, e)
    b1 = b1 / jnp.sqrt(jnp.sum(b1 * b1))
    return jnp.stack([b1, jnp.cross(u, b1)])


def split_system(kin: Pass, lam: ArrayLike) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(A (7, 5) m/rad, b (2, 3) the shaft's normals, u (3,) the unit axis) at a kinematics
    pass (either implementation) with the incision at fraction lam of P6 -> P7."""
    tool = tool_jacobians(kin)
    d = tool.p7 - tool.p6
    u = d / jnp.sqrt(jnp.sum(d * d))
    b = shaft_normals(u)
    J_c = tool.J6 + lam * (tool.J7 - tool.J6)
    A = jnp.concatenate([mm(b, J_c), mm(b, tool.J7), mm(u[None], tool.J7)]).T
    return A, b, u


def split_forces(
    kin: Pass, lam: ArrayLike, r: ArrayLike, weights: ArrayLike | None = None
) -> Split:
    """The incision's lateral force and the tip force (module docstring) from a residual.

    kin: the kinematics pass at the measured q; lam: () the incision's fraction of the shaft;
    r: (7,) N*m the observer's residual; weights: (7,) the diagonal of W (None: identity), e.g.
    the inverse variance of each joint's residual. Returns `Split`."""
    x, _, b, u, ident = _solve(kin, lam, r, weights)
    return Split(mm(x[:2], b), mm(x[2:4], b) + x[4] * u, ident)


def explained_torque(kin: Pass, lam: ArrayLike, r: ArrayLike) -> jax.Array:
    """(7,) N*m: the part of the residual r (7,) N*m that the two forces of `split_forces`
    explain, `A x`; `r` less it is what neither force can make (the observer's scale fit reads
    it, `rcm_jax.core.observer.scale_moments`)."""
    x, A, _, _, _ = _solve(kin, lam, r, None)
    return mm(A, x)


def _solve(kin: Pass, lam: ArrayLike, r: ArrayLike, weights: ArrayLike | None):
    """(x (5,), A (7, 5), b (2, 3), u (3,), identifiability ()): `split_forces`'s solution."""
    A, b, u = split_system(kin, lam)
    Aw = A if weights is None else A * jnp.sqrt(weights)[:, None]
    ident = identifiability(Aw)
    G = mm(Aw.T, Aw)  # 5 x 5
    tip_scale = 0.5 * (G[2, 2] + G[3, 3])
    # the tip's lateral columns damped only below IDENT_MIN, to a floor of IDENT_MIN: exact
    # where identifiable, continuous towards the single-point estimate where not
    mu2 = jnp.maximum(IDENT_MIN**2 - ident**2, 0.0) * tip_scale
    D = jnp.asarray([0.0, 0.0, 1.0, 1.0, 0.0], G.dtype)
    eps = 8.0 * jnp.finfo(G.dtype).eps * jnp.trace(G) / 5.0
    rw = r if weights is None else r * jnp.sqrt(weights)
    x = spd_solve(G + jnp.diag(mu2 * D + eps), mm(Aw.T, rw))
    return x, A, b, u, ident


def identifiability(A: jax.Array) -> jax.Array:
    """() in [0, 1]: how well the tip's lateral force is told from the incision's, the smallest
    singular value of A's tip-lateral columns (2, 3) on the orthogonal complement of the other
    three, over their RMS singular value (`rcm_jax.core.trocar.restricted_sigma_min`, closed
    form). About the lever (1 - lam) L over the distance of the incision from the shoulder;
    0 with the tip at the incision."""
    other = jnp.stack([A[:, 0], A[:, 1], A[:, 4]])
    tip = jnp.stack([A[:, 2], A[:, 3]])
    rms = jnp.sqrt(jnp.sum(tip * tip) / 2.0 + 1e-300)
    return restricted_sigma_min(other, tip) / rms

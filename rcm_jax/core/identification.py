"""A physically consistent parameter set with the same joint-space dynamics.

The joint torques of a fixed-base chain are linear in the 70 standard inertial parameters
`pi_i = [m, m c (3), I_o (6)]` (per link, in its DH frame, inertia about the frame origin):
`tau = Y(q, qd, qdd) pi`. Only the row space of the stacked regressor (the base parameters) reaches
the torques; moving `pi` along the null space changes nothing a joint can feel. We search that
affine set for parameters whose 4x4 pseudo-inertias `J_i = [[Sigma, h], [h^T, m]]` are positive
definite, which is exactly physical consistency (Wensing, Kim, Slotine 2017): each link is
parametrized by a log-Cholesky factor of `J_i` (Rucker & Wensing 2022), so every candidate is
consistent; optax minimises the torque mismatch; an exact final projection onto the affine set
removes the remaining identifiable difference, and the result is checked to still be consistent.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rcm_jax.core.dynamics import rnea
from rcm_jax.core.params import ArmParams, inertia_consistency

_IU = np.triu_indices(4)


def _skew_sq(c):
    """c.c I - c c^T, the parallel-axis tensor of a unit mass at c."""
    return jnp.dot(c, c) * jnp.eye(3, dtype=c.dtype) - jnp.outer(c, c)


def standard_vector(mass, com, inertia_com) -> jax.Array:
    """(10,) [m, mcx, mcy, mcz, Ixx, Iyy, Izz, Ixy, Ixz, Iyz] with inertia about the origin."""
    I_o = inertia_com + mass * _skew_sq(com)
    return jnp.concatenate(
        [
            mass[None],
            mass * com,
            jnp.stack([I_o[0, 0], I_o[1, 1], I_o[2, 2], I_o[0, 1], I_o[0, 2], I_o[1, 2]]),
        ]
    )


def from_standard_vector(pi):
    """(10,) standard vector -> (mass (), com (3,), inertia about COM (3, 3))."""
    m, h = pi[0], pi[1:4]
    xx, yy, zz, xy, xz, yz = pi[4:]
    I_o = jnp.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    c = h / m
    return m, c, I_o - m * _skew_sq(c)


def params_to_pi(params: ArmParams) -> jax.Array:
    """(70,) stacked standard parameters of the 7 links."""
    return jax.vmap(standard_vector)(params.mass, params.com, params.inertia).reshape(-1)


def pi_to_params(params: ArmParams, pi) -> ArmParams:
    """Replace the inertial parameters of `params` by the (70,) standard vector `pi`."""
    m, c, inertia = jax.vmap(from_standard_vector)(pi.reshape(7, 10))
    return params.replace(mass=m, com=c, inertia=inertia)


def pseudo_inertia(pi10) -> jax.Array:
    """(4, 4) pseudo-inertia of one link from its (10,) standard vector."""
    m, h = pi10[0], pi10[1:4]
    xx, yy, zz, xy, xz, yz = pi10[4:]
    I_o = jnp.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    sigma = 0.5 * jnp.trace(I_o) * jnp.eye(3, dtype=pi10.dtype) - I_o
    return jnp.block([[sigma, h[:, None]], [h[None, :], m[None, None]]])


def _pi_from_cholesky(theta) -> jax.Array:
    """(7, 10) log-Cholesky parameters -> (70,) standard vector; J = U U^T, diag(U) = exp."""

    def one(t):
        U = jnp.zeros((4, 4), t.dtype).at[_IU].set(t)
        U = U.at[jnp.diag_indices(4)].set(jnp.exp(jnp.diag(U)))
        J = U @ U.T
        sigma, h, m = J[:3, :3], J[:3, 3], J[3, 3]
        I_o = jnp.trace(sigma) * jnp.eye(3, dtype=t.dtype) - sigma
        return jnp.concatenate(
            [
                m[None],
                h,
                jnp.stack([I_o[0, 0], I_o[1, 1], I_o[2, 2], I_o[0, 1], I_o[0, 2], I_o[1, 2]]),
            ]
        )

    return jax.vmap(one)(theta).reshape(-1)


def _cholesky_from_pi(pi) -> jax.Array:
    """(70,) standard vector with positive-definite pseudo-inertias -> (7, 10) log-Cholesky."""
    out = []
    for k in range(7):
        J = np.asarray(pseudo_inertia(jnp.asarray(pi[10 * k : 10 * k + 10])))
        # J = U U^T with U upper triangular: flip, lower Cholesky, flip back.
        P = np.eye(4)[::-1]
        L = np.linalg.cholesky(P @ J @ P)
        U = P @ L @ P
        t = U[_IU].copy()
        diag_pos = [i for i, (r, c) in enumerate(zip(*_IU, strict=True)) if r == c]
        t[diag_pos] = np.log(np.diag(U))
        out.append(t)
    return np.stack(out)


def regressor(params: ArmParams, q, qd, qdd) -> jax.Array:
    """(7, 70) joint-torque regressor Y with `rnea(q, qd, qdd) = Y pi` (friction excluded)."""

    def tau(pi):
        return rnea(pi_to_params(params, pi), q, qd, qdd, friction=False)

    return jax.jacfwd(tau)(params_to_pi(params))


def _nearest_consistent(pi, margin) -> np.ndarray:
    """Start point: clip each pseudo-inertia's eigenvalues to >= margin * its largest."""
    out = []
    for k in range(7):
        J = np.asarray(pseudo_inertia(jnp.asarray(pi[10 * k : 10 * k + 10])))
        w, V = np.linalg.eigh(J)
        w = np.maximum(w, margin * w.max())
        J = (V * w) @ V.T
        sigma, h, m = J[:3, :3], J[:3, 3], J[3, 3]
        I_o = np.trace(sigma) * np.eye(3) - sigma
        out.append([m, *h, I_o[0, 0], I_o[1, 1], I_o[2, 2], I_o[0, 1], I_o[0, 2], I_o[1, 2]])
    return np.concatenate(out)


@dataclasses.dataclass(frozen=True)
class ConsistencyReport:
    """How the physically consistent set was found and how close it is."""

    n_parameters: int  # 70
    n_identifiable: int  # rank of the stacked regressor (base parameters)
    max_torque_difference: float  # N*m, held-out random states
    max_torque: float  # N*m, largest |tau| on the same states
    min_pseudo_inertia_eigenvalue: tuple[float, ...]  # per link, kg*m^2
    fit_steps: int
    final_loss: float  # squared identifiable mismatch before the exact projection

    def describe(self) -> str:
        return (
            f"{self.n_identifiable} of {self.n_parameters} inertial parameter combinations are "
            f"identifiable; max joint-torque difference on held-out states "
            f"{self.max_torque_difference:.3e} N*m (torques up to {self.max_torque:.1f} N*m)"
        )


def _random_states(key, n, params: ArmParams, dtype):
    kq, kv, ka = jax.random.split(key, 3)
    q = jax.random.uniform(kq, (n, 7), dtype, params.q_min, params.q_max)
    qd = jax.random.uniform(kv, (n, 7), dtype, -1, 1) * params.qd_max
    qdd = jax.random.uniform(ka, (n, 7), dtype, -10.0, 10.0)
    return q, qd, qdd


def physically_consistent(
    params: ArmParams,
    *,
    n_states: int = 200,
    steps: int = 3000,
    learning_rate: float = 3e-2,
    seed: int = 0,
    margin: float = 1e-3,
    return_report: bool = False,
):
    """A parameter set with physically consistent inertias and the joint torques of `params`.

    Works in the dtype of `params` (use x64 for a 1e-8 N*m match). Kinematics, friction, limits and
    gravity are kept; only mass, centre of mass and inertia change. The equality holds for every
    state under the gravity of `params` (base z here), because the fit matches the stacked
    regressor's row space exactly.

    Returns the new `ArmParams`, or `(params, ConsistencyReport)` with `return_report=True`.
    Raises RuntimeError if no consistent set with a positive margin is found.
    """
    dtype = params.mass.dtype
    key = jax.random.PRNGKey(seed)
    k_fit, k_test = jax.random.split(key)
    Y = jax.vmap(lambda q, v, a: regressor(params, q, v, a))(
        *_random_states(k_fit, n_states, params, dtype)
    )
    Y = np.asarray(Y, np.float64).reshape(-1, 70)
    pi_table = np.asarray(params_to_pi(params), np.float64)
    # Column scaling so that kg and kg*m^2 columns weigh alike in the rank decision.
    scale = np.linalg.norm(Y, axis=0)
    scale = np.where(scale > 1e-9 * scale.max(), scale, 1.0)  # unreachable columns: no scaling
    _, s, Vt = np.linalg.svd(Y / scale, full_matrices=False)
    rank = int(np.sum(s > s[0] * 1e-10))
    V_r = Vt[:rank].T  # (70, r) identifiable directions of the scaled vector pi * scale

    def identifiable_residual(pi):
        return V_r.T @ ((pi - pi_table) * scale)

    target = jnp.asarray(V_r.T @ (pi_table * scale), dtype)
    V_rj = jnp.asarray(V_r, dtype)
    scale_j = jnp.asarray(scale, dtype)
    pi_table_j = jnp.asarray(pi_table, dtype)

    def loss(theta):
        pi = _pi_from_cholesky(theta)
        r = V_rj.T @ (pi * scale_j) - target
        # A weak pull toward the table's masses keeps the unidentifiable part close to it.
        pull = jnp.sum(
            ((pi - pi_table_j).reshape(7, 10)[:, 0] / pi_table_j.reshape(7, 10)[:, 0]) ** 2
        )
        return jnp.sum(r**2) + 1e-8 * pull

    theta = jnp.asarray(_cholesky_from_pi(_nearest_consistent(pi_table, margin)), dtype)
    schedule = optax.cosine_decay_schedule(learning_rate, steps, alpha=1e-3)
    opt = optax.adam(schedule)
    state = opt.init(theta)

    @jax.jit
    def run(theta, state):
        def body(carry, _):
            theta, state = carry
            value, grad = jax.value_and_grad(loss)(theta)
            updates, state = opt.update(grad, state, theta)
            return (optax.apply_updates(theta, updates), state), value

        return jax.lax.scan(body, (theta, state), None, length=steps)

    (theta, _), losses = run(theta, state)
    final_loss = float(losses[-1])
    pi_fit = np.asarray(_pi_from_cholesky(theta), np.float64)
    # Exact projection onto {pi : V_r^T (pi * scale) = V_r^T (pi_table * scale)}.
    pi_star = pi_fit - (V_r @ identifiable_residual(pi_fit)) / scale
    min_eig = tuple(
        float(
            np.linalg.eigvalsh(
                np.asarray(pseudo_inertia(jnp.asarray(pi_star[10 * k : 10 * k + 10])))
            ).min()
        )
        for k in range(7)
    )
    out = pi_to_params(params, jnp.asarray(pi_star, dtype))
    bad = [r for r in inertia_consistency(out) if not r.consistent]
    if bad or min(min_eig) <= 0 or not np.all(np.asarray(out.mass) > 0):
        raise RuntimeError(
            "physically_consistent: no consistent set found; "
            + "; ".join(r.describe() for r in bad)
        )
    if not return_report:
        return out
    q, qd, qdd = _random_states(k_test, 500, params, dtype)
    tau_a = jax.vmap(lambda a, b, c: rnea(params, a, b, c))(q, qd, qdd)
    tau_b = jax.vmap(lambda a, b, c: rnea(out, a, b, c))(q, qd, qdd)
    report = ConsistencyReport(
        n_parameters=70,
        n_identifiable=rank,
        max_torque_difference=float(jnp.max(jnp.abs(tau_a - tau_b))),
        max_torque=float(jnp.max(jnp.abs(tau_a))),
        min_pseudo_inertia_eigenvalue=min_eig,
        fit_steps=steps,
        final_loss=final_loss,
    )
    return out, report

"""Products of small matrices and vectors written as multiply-and-sum.

`mm(a, b)` is `a @ b` for the 3x3, 4x4, 6x7 and 7x7 operands of one arm. XLA compiles a dot
into its own kernel that nothing is fused into (on the CPU also the slices that feed it, each
copied out first), so a control step of one arm ran about a hundred such kernels; as
multiply-and-sum the products fuse with their neighbours. Measured side by side on a 2-core
CPU (`results/bench/small_products_cpu.md`), the reference step of the `model` backend ran 4.6x
faster for one member and 1.75x for 1024, the `mjx` backend's 2.3x for 1024. The result equals
`a @ b` to rounding (the sums run in another order, and XLA may contract a product and a sum
differently in different fusions). Under `vmap` the batch axis is added as by `@`.

`spd_solve(A, b)` is `jnp.linalg.solve(A, b)` for the small symmetric positive definite systems
of the step (the mass matrix, the damped least-squares system of the RCM law, the force
estimate's normal equations) by an unrolled LDL^T factorisation. A general `solve` is a pivoted
LU library call: on a GPU several kernels that XLA cannot fuse nor capture in its CUDA graphs
(which it then splits around them), and its gradient more of them. Its derivatives are
implicit (`jax.custom_jvp`, `dx = A^-1 (db - dA x)`), so reverse mode substitutes once more with
the same factors instead of transposing the factorisation; `ldl_factor` names the factors
"ldl" (`jax.ad_checkpoint.checkpoint_name`) for checkpoint policies that keep them (the
rollout's, `rcm_jax.loop.sim.rollout`). Measured on an H100 (`results/bench/gpu.md`, reports
AH-AI), the tuning gradient at 16384 members ran 1.11x faster with this solve's implicit
derivative, 1.15x with `forward_dynamics`'s too, 1.18x with the factors kept.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name
from jax.typing import ArrayLike


def mm(a: ArrayLike, b: ArrayLike) -> jax.Array:
    """`a @ b` for 1-D and 2-D operands (matrix-matrix, matrix-vector, vector-matrix and the
    inner product), as multiply-and-sum."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    if a.ndim not in (1, 2) or b.ndim not in (1, 2):
        raise ValueError(f"mm: expected 1-D or 2-D operands, got shapes {a.shape} and {b.shape}")
    if a.shape[-1] != b.shape[0]:
        raise ValueError(f"mm: inner dimensions differ: {a.shape} @ {b.shape}")
    if b.ndim == 1:  # (n, k) @ (k,) or (k,) @ (k,)
        return jnp.sum(a * b, axis=-1)
    if a.ndim == 1:  # (k,) @ (k, m)
        return jnp.sum(a[:, None] * b, axis=0)
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def running_sum(x: ArrayLike, reverse: bool = False) -> jax.Array:
    """The running sum of x (n, ...) over its leading axis (`jnp.cumsum(x, axis=0)`; with
    `reverse`, `sum_{k >= i} x_k`); n is 7 here (the links).

    XLA lowers a cumsum to a reduce-window, which on a GPU fuses poorly with its neighbours and
    transposes into more of them, while on the CPU it is the fastest form. So the program is
    chosen per platform (`jax.lax.platform_dependent`; the other form is not compiled): the
    cumsum on the CPU, elsewhere a multiply-and-sum with a constant triangular matrix. On an
    H200 (`results/bench/gpu.md`, reports AK-AL; each against the same call's baseline) the
    tuning gradient with the written-out momentum pass ran 1.05x the baseline with the
    triangular form, 1.01x with the cumsum and 0.85x with n - 1 additions of rows and a stack;
    on a 2-core CPU the closed loop (64 and 1024 members) ran 0.5-0.8x as fast with the
    triangular form as with the cumsum (runs alternated on a noisy host).
    The forms equal each other to rounding (the sums run in another order)."""
    x = jnp.asarray(x)
    return jax.lax.platform_dependent(
        x,
        cpu=functools.partial(_running_sum_cumsum, reverse=reverse),
        default=functools.partial(_running_sum_triangular, reverse=reverse),
    )


def _running_sum_cumsum(x: jax.Array, reverse: bool = False) -> jax.Array:
    """`running_sum` by `jnp.cumsum` (the CPU's form)."""
    return jnp.cumsum(x[::-1], axis=0)[::-1] if reverse else jnp.cumsum(x, axis=0)


def _running_sum_triangular(x: jax.Array, reverse: bool = False) -> jax.Array:
    """`running_sum` as multiply-and-sum with a constant triangular matrix (the GPU's form)."""
    n = x.shape[0]
    T = np.triu(np.ones((n, n))) if reverse else np.tril(np.ones((n, n)))
    T = jnp.asarray(T.reshape((n, n) + (1,) * (x.ndim - 1)), x.dtype)
    return jnp.sum(T * x[None], axis=1)


def ldl_factor(A: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """(L, d) of `A = (I + L) diag(d) (I + L)^T` for a small symmetric positive definite A (n, n)
    (only its lower triangle is read): L (n, n) strictly lower, d (n,), by an LDL^T factorisation
    without pivoting, unrolled over the n columns (each column a rank-one update of the whole
    matrix under constant masks, so XLA sees n short chains of elementwise arithmetic)."""
    A = jnp.asarray(A)
    n = A.shape[-1]
    below = np.tril(np.ones((n, n), bool), -1)  # below[i, j]: i > j
    S, cols, d = A, [], []
    for j in range(n):
        c = jnp.where(below[:, j], S[:, j], 0.0)  # column j of the Schur complement, below j
        dj = S[j, j]
        lj = c / dj
        S = S - jnp.outer(lj, c)  # only rows and columns > j are read from here on
        cols.append(lj)
        d.append(dj)
    return checkpoint_name(jnp.stack(cols, axis=1), "ldl"), checkpoint_name(jnp.stack(d), "ldl")


def ldl_substitute(L: ArrayLike, d: ArrayLike, b: ArrayLike) -> jax.Array:
    """`A^-1 b` from `ldl_factor(A) = (L, d)`, b (n,) or (n, k): the two triangular
    substitutions, each step a whole-vector update. Linear in b (so its transpose, the
    reverse-mode pass of a solve, is the same substitution of the symmetric A)."""
    L, d, b = jnp.asarray(L), jnp.asarray(d), jnp.asarray(b)
    n = L.shape[-1]
    y = b if b.ndim == 2 else b[:, None]
    for j in range(n):  # (I + L) y = b, column by column
        y = y - L[:, j, None] * y[j]
    x = y / d[:, None]
    for j in reversed(range(n)):  # (I + L)^T x = z: row j from the rows below it
        x = x - jnp.asarray(np.eye(n)[:, j, None], x.dtype) * jnp.sum(L[:, j, None] * x, axis=0)
    return x if b.ndim == 2 else x[:, 0]


def lower_symmetric(A: ArrayLike) -> jax.Array:
    """The symmetric matrix that A's lower triangle (diagonal included) defines, (n, n)."""
    A = jnp.asarray(A)
    return jnp.where(np.tril(np.ones(A.shape, bool)), A, A.T)


def spd_solve(A: ArrayLike, b: ArrayLike) -> jax.Array:
    """`A^-1 b` for a small symmetric positive definite A (n, n) (only its lower triangle is
    read) and b (n,) or (n, k): `ldl_factor` and `ldl_substitute`. (`rcm_jax.core.scalar.
    ldl_solve`, the same factorisation entry by entry for the fast path's batch-last scalars,
    compiled the vmapped closed loop of 64 members in 73 s instead of 8 s on the CPU, and its
    gradient in 100 s instead of 30 s.) Without pivoting it needs A positive definite: a zero
    or negative pivot gives inf or a wrong answer, not an error (under jit nothing can be
    checked); the callers' matrices are a mass matrix plus a damping and J W J^T plus mu^2 I.

    Derivatives are implicit (`jax.custom_jvp`): `dx = A^-1 (db - dA x)` with the primal's
    factors, dA read as `lower_symmetric` reads A, so reverse mode runs one more substitution
    and an outer product instead of the transposed factorisation."""
    A, b = jnp.asarray(A), jnp.asarray(b)
    n = A.shape[-1]
    if A.shape != (n, n) or b.ndim not in (1, 2) or b.shape[0] != n:
        raise ValueError(
            f"spd_solve: expected A (n, n) and b (n,) or (n, k), got {A.shape}, {b.shape}"
        )
    return _spd_solve(A, b)


@jax.custom_jvp
def _spd_solve(A, b):
    return ldl_substitute(*ldl_factor(A), b)


@_spd_solve.defjvp
def _spd_solve_jvp(primals, tangents):
    A, b = primals
    dA, db = tangents
    L, d = ldl_factor(A)
    x = ldl_substitute(L, d, b)
    return x, ldl_substitute(L, d, db - mm(lower_symmetric(dA), x))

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
(which it then splits around them), and its gradient more of them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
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


def spd_solve(A: ArrayLike, b: ArrayLike) -> jax.Array:
    """`A^-1 b` for a small symmetric positive definite A (n, n) (only its lower triangle is
    read) and b (n,) or (n, k), by an LDL^T factorisation without pivoting, unrolled over the
    n columns: each column a rank-one update of the whole matrix and each substitution step a
    whole-vector update, under constant masks, so XLA sees n short chains of elementwise
    arithmetic and small sums. (`rcm_jax.core.scalar.ldl_solve`, the same factorisation entry
    by entry for the fast path's batch-last scalars, compiled the vmapped closed loop of 64
    members in 73 s instead of 8 s on the CPU, and its gradient in 100 s instead of 30 s.)
    Without pivoting it needs A positive definite: a zero or negative pivot gives inf or a
    wrong answer, not an error (under jit nothing can be checked); the callers' matrices are
    a mass matrix plus a damping and J W J^T plus mu^2 I."""
    A, b = jnp.asarray(A), jnp.asarray(b)
    n = A.shape[-1]
    if A.shape != (n, n) or b.ndim not in (1, 2) or b.shape[0] != n:
        raise ValueError(
            f"spd_solve: expected A (n, n) and b (n,) or (n, k), got {A.shape}, {b.shape}"
        )
    below = np.tril(np.ones((n, n), bool), -1)  # below[i, j]: i > j
    S, cols, d = A, [], []
    for j in range(n):
        c = jnp.where(below[:, j], S[:, j], 0.0)  # column j of the Schur complement, below j
        dj = S[j, j]
        lj = c / dj
        S = S - jnp.outer(lj, c)  # only rows and columns > j are read from here on
        cols.append(lj)
        d.append(dj)
    L = jnp.stack(cols, axis=1)  # strictly lower
    y = b if b.ndim == 2 else b[:, None]
    for j in range(n):  # L y = b, column by column
        y = y - L[:, j, None] * y[j]
    z = y / jnp.stack(d)[:, None]
    x = z
    for j in reversed(range(n)):  # L^T x = z: row j from the rows below it
        x = x - jnp.asarray(np.eye(n)[:, j, None], x.dtype) * jnp.sum(L[:, j, None] * x, axis=0)
    return x if b.ndim == 2 else x[:, 0]

"""Products of small matrices and vectors written as multiply-and-sum.

`mm(a, b)` is `a @ b` for the 3x3, 4x4, 6x7 and 7x7 operands of one arm. XLA compiles a dot
into its own kernel that nothing is fused into (on the CPU also the slices that feed it, each
copied out first), so a control step of one arm ran about a hundred such kernels; as
multiply-and-sum the products fuse with their neighbours. Measured side by side on a 2-core
CPU (`results/bench/small_products_cpu.md`), the reference step of the `model` backend ran 4.6x
faster for one member and 1.75x for 1024, the `mjx` backend's 2.3x for 1024. The result equals
`a @ b` to rounding (the sums run in another order, and XLA may contract a product and a sum
differently in different fusions). Under `vmap` the batch axis is added as by `@`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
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

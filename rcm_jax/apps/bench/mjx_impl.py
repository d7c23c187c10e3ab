"""MJX's own implementations side by side (part "mjx-impl" of `rcm-jax bench`): `mjx.step` on
the packaged MJCF, constraint-free as the `mjx` backend loads it, under `impl="jax"` (what the
backend uses) and `impl="warp"` (MuJoCo Warp through `mujoco-mjx`'s `warp` extra, which
needs `warp-lang`: `pip install "rcm_jax[warp]"`).

Each row times one jitted call that vmaps `steps` MJX steps (one physics substep each, the
constant torques of its member) over `batch` random states (`reference.random_states`), and
records whether `jax.grad` of a 2-step rollout with respect to the torques runs: the `mjx`
backend exists for its gradients (`rcm-jax tune`), so an implementation without them cannot
replace `impl="jax"` there. A failure of an implementation (not installed, no device, a
gradient it does not define) becomes the row's `error` or `grad` text, not an exception.

This is MJX's step alone, not the closed loop: the `mjx` backend also rebuilds its data from
(q, qd) each control step and changes `dof_damping` per substep (`rcm_jax.loop.physics`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rcm_jax.apps.bench.reference.data import mjcf_model, random_states
from rcm_jax.apps.bench.timing import timed

IMPLS = ("jax", "warp")
C_MEMBERS = 16  # members also stepped by MuJoCo C in float64, the rows' oracle


def _rollout(impl: str, steps: int):
    """f(q, qd, tau) -> final qpos, each (batch, 7): `steps` MJX steps of each member."""
    from mujoco import mjx

    m = mjcf_model()
    model = mjx.put_model(m, impl=impl)
    # the warp implementation allocates its data from the MjModel, the JAX one from the model
    data0 = mjx.make_data(m if impl == "warp" else model, impl=impl)

    def one(q, qd, tau, n=steps):
        d = data0.replace(qpos=q, qvel=qd, ctrl=tau)
        d, _ = jax.lax.scan(lambda d, _: (mjx.step(model, d), None), d, None, length=n)
        return d.qpos

    def rollout(q, qd, tau, n=steps):
        return jax.vmap(lambda a, b, c: one(a, b, c, n))(q, qd, tau)

    return rollout


def _mujoco_c(q, qd, tau, steps: int) -> np.ndarray:
    """Final qpos (k, 7) of `steps` `mj_step` calls of MuJoCo C (float64) from each state."""
    import mujoco

    m = mjcf_model()
    d = mujoco.MjData(m)
    out = []
    for k in range(len(q)):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.ctrl[:] = q[k], qd[k], tau[k]
        for _ in range(steps):
            mujoco.mj_step(m, d)
        out.append(d.qpos.copy())
    return np.array(out)


def _short(e: BaseException) -> str:
    """The error's type and first sentence, on one line."""
    text = " ".join(str(e).split()).split(". ")[0]
    return f"{type(e).__name__}: {text[:200]}"


def mjx_impl_rows(
    n: int, steps: int, repeats: int = 3, impls=IMPLS, dtype=jnp.float32, grad: bool = True
) -> list[dict]:
    """One row per implementation: MJX steps/s of `n` members over `steps` steps, compile
    time, the largest |qpos| difference (rad) from `impl="jax"` on the same inputs and from
    MuJoCo C in float64 on the first `C_MEMBERS`, and whether its gradient runs ("ok" or the
    error; `grad=False` skips that check, a compile of a minute for impl jax on a 2-core
    CPU). Random states and torques: over 100 steps float32 rounding alone grows to about
    1e-3 rad in some members, in both implementations alike."""
    q, qd, _ = random_states(n, seed=3)
    qd = qd * 0.1
    tau = np.random.default_rng(4).uniform(-5.0, 5.0, (n, 7))
    args = tuple(jnp.asarray(x, dtype) for x in (q, qd, tau))
    k = min(n, C_MEMBERS)
    q_c = _mujoco_c(q[:k], qd[:k], tau[:k], steps)
    rows, q_jax = [], None
    for impl in impls:
        row = dict(part="mjx-impl", impl=impl, batch=n, steps=steps, dtype=str(jnp.dtype(dtype)))
        try:
            rollout = _rollout(impl, steps)
            fn = jax.jit(rollout)
            first, run_s, out = timed(fn, *args, repeats=repeats)
            out = np.asarray(out, np.float64)
        except Exception as e:  # noqa: BLE001 - not installed, no device, ...: report it
            rows.append(dict(row, error=_short(e)))
            continue
        if impl == "jax":
            q_jax = out
        row.update(
            compile_s=first - run_s,
            run_s=run_s,
            steps_per_s=n * steps / run_s,
            max_dq_vs_jax=None if q_jax is None else float(np.max(np.abs(out - q_jax))),
            max_dq_vs_mujoco_c=float(np.max(np.abs(out[:k] - q_c))),
        )
        if not grad:
            rows.append(row)
            continue
        try:
            grad_fn = jax.jit(
                jax.grad(lambda t, f=rollout: jnp.sum(f(args[0], args[1], t, 2) ** 2))
            )
            g = np.asarray(grad_fn(args[2]))
            row["grad"] = "ok" if np.all(np.isfinite(g)) else "not finite"
        except Exception as e:  # noqa: BLE001 - a gradient the implementation does not define
            row["grad"] = _short(e)
        rows.append(row)
    return rows

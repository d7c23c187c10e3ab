"""The rcm_jax kernel rows of `rcm-jax bench` (part "kernels"): one arm's RNEA, mass matrix,
Jacobians, RCM control step and observer step, jitted and vmapped over a batch of random states
(the same states as the CPU references, `rcm_jax.apps.bench.reference`), with XLA's flop count.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rcm_jax.apps.bench.reference.data import random_states
from rcm_jax.apps.bench.timing import timed
from rcm_jax.apps.bench.xla_program import cost
from rcm_jax.core import dynamics, kinematics, observer, rcm
from rcm_jax.core import scalar as sk
from rcm_jax.core.params import Q_CONV, ArmParams, lwr4plus
from rcm_jax.loop.scenario import make_scenario

# name of the function in `kernel_fns`: (kernel, what rcm_jax computes)
KERNELS = {
    "rnea": ("rnea", "RNEA"),
    "crba": ("mass_matrix", "CRBA"),
    "mass_matrix_ne": ("mass_matrix", "7 Newton-Euler columns"),
    "jacobians": ("jacobian", "P6/P7 Jacobians"),
    "control_step": ("control_step", "RCM law eq. 3.10"),
    "observer_step": ("observer_step", "observer + force estimate"),
    "rnea_scalar": ("rnea", "scalar RNEA"),
    "crba_scalar": ("mass_matrix", "scalar CRBA"),
    "rnea_scalar_loops": ("rnea", "scalar RNEA, one loop per output"),
    "crba_scalar_loops": ("mass_matrix", "scalar CRBA, one loop per output"),
    "rnea_links": ("rnea", "scalar RNEA in link frames"),
}
# kernels of `rcm_jax.core.scalar`, the fast path's: vmapped with the batch axis last (states
# (7, n)), each scalar of their formulas one contiguous row of the batch. They return what the
# fast step consumes, one (n,) row per scalar (tau: 7 rows; B: 7 x 7 rows), not one stacked
# array: XLA's CPU backend fuses a stack of rows into one loop that recomputes each row's whole
# expression (the scalar CRBA stacked to (7, 7, n) ran at 1.6e5 calls/s, as rows 1.2e6).
BATCH_LAST = (
    "rnea_scalar",
    "crba_scalar",
    "rnea_scalar_loops",
    "crba_scalar_loops",
    "rnea_links",
)
# the same kernels compiled without the multi-output fusion that `rcm_jax.configure_xla_cpu`
# turns on for the closed loop (XLA's backend options of this compile only, replacing the
# process's): each output becomes one loop over the batch that recomputes what it reads, where
# multi-output fusion split the scalar RNEA into about 90 loops (measured on the 2-core CPU,
# float64, 4096 states: 8.1e5 calls/s against 4.6e5; the scalar CRBA loses, 2.7e5 against
# 6.4e5). Users get the same with `jax.jit(f, compiler_options=SINGLE_LOOPS)`.
SINGLE_LOOPS = {"xla_backend_extra_options": ""}
_LOOPS = ("rnea_scalar_loops", "crba_scalar_loops")


def kernel_fns(params: ArmParams) -> dict:
    """{name of KERNELS: f(q, qd, qdd) for one arm}: q, qd, qdd (7,) rad, rad/s, rad/s^2."""
    sc = make_scenario({"task": {"q0": list(Q_CONV)}}, dtype=params.mass.dtype)
    target = rcm.RCMTarget(
        kinematics.world_to_base(params, sc.trocar_world), sc.lambda0, sc.gamma_d, sc.psi_d_world
    )
    K0 = sc.K_0

    def control_step(q, qd, qdd):
        xdot, _ = rcm.rcm_control(params, sc.gains, q, sc.lambda0, target, sc.options)
        return xdot

    def observer_step(q, qd, qdd):
        st = observer.ObserverState(jnp.zeros_like(q), jnp.zeros_like(q))
        new = observer.observer_update(params, K0, st, q, qd, qdd, 1e-3)
        _, _, J6, J7 = kinematics.p6_p7_jacobians(params, q)
        return observer.force_from_residual(J6 + sc.lambda0 * (J7 - J6), new.r)

    fns = {
        "rnea": lambda q, qd, qdd: dynamics.rnea(params, q, qd, qdd),
        "crba": lambda q, qd, qdd: dynamics.crba(params, q),
        "mass_matrix_ne": lambda q, qd, qdd: dynamics.mass_matrix_ne(params, q),
        "jacobians": lambda q, qd, qdd: kinematics.p6_p7_jacobians(params, q)[2:],
        "control_step": control_step,
        "observer_step": observer_step,
        "rnea_scalar": lambda q, qd, qdd: sk.rnea(params, sk.chain(params, q), qd, qdd),
        "crba_scalar": lambda q, qd, qdd: sk.crba(params, sk.chain(params, q)),
        "rnea_links": lambda q, qd, qdd: sk.rnea_links(params, q, qd, qdd),
    }
    # the same functions, compiled with other options (`kernel_program`)
    fns.update({f"{name}_loops": fns[name] for name in ("rnea_scalar", "crba_scalar")})
    return fns


def kernel_program(kernel: str, n: int, x64: bool):
    """(`kernel` jitted and vmapped over n states, the states `reference.random_states(n)`
    (q, qd, qdd), each (n, 7), the dtype). Call inside `jax.enable_x64(x64)`, so the parameters
    take that context's dtype."""
    dtype = jnp.float64 if x64 else jnp.float32
    states = tuple(jnp.asarray(x, dtype) for x in random_states(n))
    if kernel in BATCH_LAST:
        fn = jax.jit(
            jax.vmap(kernel_fns(lwr4plus())[kernel], in_axes=-1, out_axes=-1),
            compiler_options=SINGLE_LOOPS if kernel in _LOOPS else None,
        )
        return fn, tuple(x.T for x in states), dtype
    fn = jax.jit(jax.vmap(kernel_fns(lwr4plus())[kernel]))
    return fn, states, dtype


def kernel_throughput(kernel: str, n: int, x64: bool = True, repeats: int = 5) -> dict:
    """rcm_jax's `kernel` vmapped over n states, jitted; calls (arm evaluations) per second."""
    with jax.enable_x64(x64):
        fn, (q, qd, qdd), dtype = kernel_program(kernel, n, x64)
        first, run, _ = timed(fn, q, qd, qdd, repeats=repeats)
        flops = cost(fn.lower(q, qd, qdd), "flops")
    name, what = KERNELS[kernel]
    return dict(
        part="kernels",
        kernel=name,
        impl=f"rcm_jax {what} (jit+vmap{', batch last, rows' if kernel in BATCH_LAST else ''})",
        batch=n,
        dtype=str(jnp.dtype(dtype)),
        threads="XLA",
        compile_s=first - run,
        run_s=run,
        calls_per_s=n / run,
        flops_per_call=None if flops is None else flops / n,
        GFLOP_per_s=None if flops is None else flops / run / 1e9,
    )

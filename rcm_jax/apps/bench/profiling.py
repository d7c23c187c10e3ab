"""The profile rows of `rcm-jax bench`: where the time of a kernel (part "profile"), of one
control step of the closed loop (part "rollout-profile") and of the tuning loss's gradient
(part "grad-profile") goes, from JAX's profiler trace
(`rcm_jax.apps.bench.trace`) and XLA's cost analysis (`rcm_jax.apps.bench.xla_program`): the
"why" of the kernel and rollout rows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rcm_jax.apps.bench.kernels import KERNELS, kernel_program
from rcm_jax.apps.bench.members import thesis_members
from rcm_jax.apps.bench.rollouts import loss_gradient_program
from rcm_jax.apps.bench.timing import timed
from rcm_jax.apps.bench.trace import by_scope, device_events, profile_trace, top_rows
from rcm_jax.apps.bench.xla_program import cost, hlo_ops
from rcm_jax.loop import sim


def kernel_profile(kernel: str, n: int, x64: bool = True, repeats: int = 3, top: int = 8):
    """Where XLA spends `kernel`'s time (vmapped over n states, jitted): JAX's profiler trace of
    `repeats` calls; every thunk is mapped to its HLO instruction, and the time is summed by
    (named scope, kind of op). Thunks of one call can overlap on several threads, so shares are
    of the summed thunk time, not of wall time. Rows: the `top` largest, then the rest."""
    with jax.enable_x64(x64):
        fn, states, dtype = kernel_program(kernel, n, x64)
        compiled = fn.lower(*states).compile()
        ops = hlo_ops(compiled.as_text())
        events, pids = profile_trace(compiled, states, repeats)
    total, count = by_scope(device_events(events, pids, ops), ops)
    if not total:
        raise RuntimeError(f"kernel_profile: no thunk of {kernel}'s program in the trace")
    all_us = sum(total.values())
    name, what = KERNELS[kernel]
    rows = []
    for (scope, kind), us in top_rows(total, count, top):
        rows.append(
            dict(
                part="profile",
                kernel=name,
                impl=f"rcm_jax {what} (jit+vmap)",
                batch=n,
                dtype=str(jnp.dtype(dtype)),
                scope=scope,
                op=kind,
                thunks=count[(scope, kind)] // repeats,
                us_per_batch=us / repeats,
                share=us / all_us,
            )
        )
    return rows


def step_cost_alone(backend: str, n: int) -> tuple[float | None, float | None]:
    """XLA's (flops, bytes accessed) per member of one control step compiled on its own, vmapped
    over n bench members; None where the backend does not report them. Outside a loop XLA's
    common-subexpression elimination can merge more than it does in a rollout's loop body: the
    `step-cost` part (`rcm_jax.apps.bench.step_cost`) reports both counts."""
    batch = thesis_members(n, 0.01, backend)
    inputs = sim.inputs_for(batch)

    def init(sc):
        return sim.init_state(sim.models_for(*inputs, sc), sc)

    def step(sc, s):
        return sim.control_step(sim.models_for(*inputs, sc), sc, s)

    compiled = jax.jit(jax.vmap(step)).lower(batch, jax.jit(jax.vmap(init))(batch)).compile()
    flops, nbytes = cost(compiled, "flops"), cost(compiled, "bytes accessed")
    return (None if flops is None else flops / n), (None if nbytes is None else nbytes / n)


def rollout_profile(backend: str, n: int, steps: int = 100, top: int = 12) -> list[dict]:
    """Where one control step of the closed loop spends its time: JAX's profiler trace of one
    rollout of `steps` control periods over n thesis members. The first row sums it up: wall
    time per step, device time per step (GPU kernels and copies, or CPU thunks summed over
    threads), kernels launched per step, and XLA's flops and bytes per member of one step
    compiled alone (with the bandwidth those bytes would need at the measured device time). The
    other rows split the device time by (named scope, kind of op)."""
    batch = thesis_members(n, steps * 1e-3, backend)
    # the program `sim.simulate_batch` runs, on the reference step (`fast=False`: the step whose
    # flops and bytes `step_cost_alone` counts; at 256 members or more `simulate_batch` takes the
    # fast step, which the rollout and step-cost parts measure)
    args = (sim.inputs_for(batch), batch)
    compiled = sim.run_batch_jit.lower(*args, False, False, False).compile()
    ops = hlo_ops(compiled.as_text())
    _, wall, _ = timed(compiled, *args, repeats=1)
    events, pids = profile_trace(compiled, args, repeats=1, warm=True)  # `timed` ran it
    dev = device_events(events, pids, ops)
    if not dev:
        raise RuntimeError(f"rollout_profile: no device work of the {backend} rollout in the trace")
    total, count = by_scope(dev, ops)
    n_steps = batch.n_steps
    dev_us = sum(us for _, us in dev) / n_steps
    flops, nbytes = step_cost_alone(backend, n)
    rows = [
        dict(
            part="rollout profile",
            backend=backend,
            step="reference",
            batch=n,
            steps=n_steps,
            scope="(one control step)",
            op="all",
            kernels_per_step=len(dev) / n_steps,
            wall_us_per_step=wall * 1e6 / n_steps,
            device_us_per_step=dev_us,
            share=1.0,
            step_flops_per_member=flops,
            step_bytes_per_member=nbytes,
            GB_per_s_needed=None if nbytes is None else nbytes * n / (dev_us * 1e3),
        )
    ]
    for (scope, kind), us in top_rows(total, count, top):
        rows.append(
            dict(
                part="rollout profile",
                backend=backend,
                step="reference",
                batch=n,
                steps=n_steps,
                scope=scope,
                op=kind,
                kernels_per_step=count[(scope, kind)] / n_steps,
                device_us_per_step=us / n_steps,
                share=us / sum(total.values()),
            )
        )
    return rows


def grad_profile(backend: str, n: int, duration: float, remat: str = "step", top: int = 16):
    """Where the tuning loss's gradient (the program of the grad part: value_and_grad through
    the reference rollouts of n bench members for `duration` s) spends its time, per control
    step, split by pass (`xla_program.pass_of`: the forward pass, the checkpointed steps run
    again, the backward pass; "-" for what the trace does not name after an op), named scope
    and kind of op; against `rollout_profile`'s
    forward step, the "why" of the gradient's ratio to the forward. The first row sums it up
    (wall and device time and kernels per control step); the others are the `top` largest
    (pass, scope, op) keys and the rest."""
    compiled, theta, batch, _ = loss_gradient_program(backend, n, duration, remat)
    ops = hlo_ops(compiled.as_text())
    args = (theta, batch)
    _, wall, _ = timed(compiled, *args, repeats=1)
    events, pids = profile_trace(compiled, args, repeats=1, warm=True)
    dev = device_events(events, pids, ops)
    if not dev:
        raise RuntimeError(f"grad_profile: no device work of the {backend} gradient in the trace")
    total, count = by_scope(dev, ops, passes=True)
    n_steps = batch.n_steps
    base = dict(part="grad profile", backend=backend, remat=remat, batch=n, steps=n_steps)
    all_us = sum(total.values())
    rows = [
        dict(
            base,
            phase="all",
            scope="(one control step)",
            op="all",
            kernels_per_step=len(dev) / n_steps,
            wall_us_per_step=wall * 1e6 / n_steps,
            device_us_per_step=sum(us for _, us in dev) / n_steps,
            share=1.0,
        )
    ]
    # the passes summed up; "-": work not named after an HLO op (a CUDA graph, a copy)
    for pass_ in ("forward", "recompute", "backward", "-"):
        keys = [k for k in total if k[0] == pass_]
        if keys:
            rows.append(
                dict(
                    base,
                    phase=pass_,
                    scope="(all)",
                    op="all",
                    kernels_per_step=sum(count[k] for k in keys) / n_steps,
                    device_us_per_step=sum(total[k] for k in keys) / n_steps,
                    share=sum(total[k] for k in keys) / all_us,
                )
            )
    for (pass_, scope, kind), us in top_rows(total, count, top):
        rows.append(
            dict(
                base,
                phase=pass_,
                scope=scope,
                op=kind,
                kernels_per_step=count[(pass_, scope, kind)] / n_steps,
                device_us_per_step=us / n_steps,
                share=us / all_us,
            )
        )
    return rows

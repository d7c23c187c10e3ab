"""Rollouts of the closed loop: one `lax.scan` per rollout, jit-compiled and batched.

The step itself is `rcm_jax.loop.step.control_step`; the physics backends (`model`, `mjx`) are in
`rcm_jax.loop.physics`. This module runs the step over a horizon (`rollout`), caches the
constants every rollout needs (default parameters, the MJCF's consistent inertials, the MJX model),
and compiles `simulate` / `simulate_batch`. The names of the step and physics modules that users
of a rollout need are re-exported here (`Trajectory`, `LoopState`, `Models`, ...).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from rcm_jax.core.params import ArmParams
from rcm_jax.loop import progress as progress_sink
from rcm_jax.loop.physics import (
    COULOMB_SMOOTHING,
    Models,
    mjx_model_for,
    physics_mjx,
    physics_model,
    simulated_params,
)
from rcm_jax.loop.scenario import Scenario
from rcm_jax.loop.step import (
    DIVERGED_Q,
    LoopState,
    ToolState,
    Trajectory,
    control_step,
    init_state,
    tool_state,
)

__all__ = [
    "COULOMB_SMOOTHING",
    "DIVERGED_Q",
    "LoopState",
    "Models",
    "SimInputs",
    "ToolState",
    "Trajectory",
    "base_mjx_model",
    "base_mjx_model_of",
    "consistent_inertials",
    "control_step",
    "default_params",
    "init_state",
    "inputs_for",
    "mjx_model_for",
    "models_for",
    "physics_mjx",
    "physics_model",
    "rollout",
    "run",
    "run_batch_jit",
    "run_jit",
    "simulate",
    "simulate_batch",
    "simulated_params",
    "stack",
    "tile",
    "tool_state",
]


def rollout(
    models: Models, sc: Scenario, progress: bool = False, remat: bool | str = False
) -> Trajectory:
    """Simulate `sc` with given models; the trajectory holds every `sc.log_every`-th step.

    One `lax.scan` over logged samples, each an inner scan over the unlogged steps, so memory is
    bounded by the number of samples. Pure: jit it, vmap it, differentiate it. With `progress`,
    about 50 updates are sent to `rcm_jax.loop.progress` through `jax.debug.callback`. With `remat`,
    each control step is wrapped in `jax.checkpoint`, so reverse-mode memory grows with the
    horizon by one loop state per step instead of all the step's intermediates (`remat=True`
    or "step"). `remat="sample"` also checkpoints each logged sample (nested checkpointing):
    memory then grows by one state per logged sample, for one more forward pass in the gradient.
    """
    if remat not in (False, True, "step", "sample"):
        raise ValueError(f"remat: expected False, True, 'step' or 'sample', got {remat!r}")
    if sc.n_steps % sc.log_every:
        raise ValueError(f"log_every ({sc.log_every}) must divide n_steps ({sc.n_steps})")
    state = init_state(models, sc)

    def step_fn(s):
        return control_step(models, sc, s)

    if remat:
        step_fn = jax.checkpoint(step_fn)

    def unlogged(s, _):
        s, _ = step_fn(s)
        return s, None

    n_samples = sc.n_steps // sc.log_every
    every = max(1, n_samples // 50)

    def advance(s):
        s, row = step_fn(s)
        if sc.log_every > 1:
            s, _ = jax.lax.scan(unlogged, s, None, length=sc.log_every - 1)
        return s, row

    if remat == "sample":
        advance = jax.checkpoint(advance)

    def sample(s, i):
        s, row = advance(s)
        if progress:
            jax.lax.cond(
                (i % every == every - 1) | (i == n_samples - 1),
                lambda: jax.debug.callback(progress_sink.report, i, n_samples),
                lambda: None,
            )
        return s, row

    _, traj = jax.lax.scan(sample, state, jnp.arange(n_samples))
    return traj


def base_mjx_model():
    """The constraint-free MJX model of the committed MJCF (impl='jax', differentiable), in the
    default float dtype of the caller (float64 under x64)."""
    return base_mjx_model_of(str(jnp.zeros(()).dtype))


def _constant_cache(maxsize: int):
    """`functools.lru_cache` for builders of constant arrays. The body runs eagerly even when the
    first call comes from inside someone's `jax.jit` (`jax.ensure_compile_time_eval`): the cache
    then holds arrays, never that trace's tracers, which a later trace would find leaked."""

    def wrap(build):
        @functools.lru_cache(maxsize=maxsize)
        @functools.wraps(build)
        def cached(*args):
            with jax.ensure_compile_time_eval():
                return build(*args)

        return cached

    return wrap


@_constant_cache(maxsize=2)
def base_mjx_model_of(dtype_name: str):
    """`base_mjx_model()` for a dtype name ('float32', 'float64'); cached."""
    from mujoco import mjx

    from rcm_jax.loop.mjcf import load_model

    return mjx.put_model(load_model(constraint_free=True), impl="jax")


@_constant_cache(maxsize=8)
def consistent_inertials(dtype_name: str) -> dict:
    """The MJCF's physically consistent inertials {mass, com, inertia} as arrays; cached."""
    from rcm_jax.loop.mjcf import read_inertials

    return {k: jnp.asarray(v, dtype_name) for k, v in read_inertials().items()}


def models_for(nominal: ArmParams, consistent: dict, mjx_base, sc: Scenario) -> Models:
    """Nominal and simulated arm for `sc`; traceable in sc's leaves (mismatch, timestep)."""
    true = simulated_params(nominal.replace(**consistent), sc)
    mjx_model = mjx_model_for(sc, mjx_base) if sc.backend == "mjx" else None
    return Models(nominal, true, mjx_model)


class SimInputs(NamedTuple):
    """The constants a rollout program takes besides the scenario (see `inputs_for`)."""

    nominal: ArmParams  # controller and observer model
    consistent: dict  # {mass, com, inertia} of the simulated arm (the MJCF's consistent set)
    mjx_base: Any  # mjx.Model of the MJCF for backend 'mjx', else None


def run(inputs: SimInputs, sc: Scenario, progress: bool = False) -> Trajectory:
    """The rollout program that `simulate` compiles: pure in `inputs` and `sc` (vmap over sc)."""
    nominal, consistent, mjx_base = inputs
    return rollout(models_for(nominal, consistent, mjx_base, sc), sc, progress)


run_jit = jax.jit(run, static_argnums=2)
run_batch_jit = jax.jit(jax.vmap(run, in_axes=(None, 0, None)), static_argnums=2)


@_constant_cache(maxsize=4)
def default_params(dtype_name: str) -> ArmParams:
    """`lwr4plus()` in a dtype ('float32', 'float64'); cached."""
    from rcm_jax.core.params import lwr4plus

    return lwr4plus()


def inputs_for(sc: Scenario, params: ArmParams | None = None) -> SimInputs:
    """The constants of `run` for `sc`: `params` (default: the thesis table) as the nominal
    model, the MJCF's consistent inertials, and the MJX model if `sc.backend == 'mjx'`."""
    nominal = default_params(str(jnp.zeros(()).dtype)) if params is None else params
    consistent = consistent_inertials(str(nominal.mass.dtype))
    mjx_base = base_mjx_model() if sc.backend == "mjx" else None
    return SimInputs(nominal, consistent, mjx_base)


def simulate(sc: Scenario, params: ArmParams | None = None, progress: bool = False) -> Trajectory:
    """Run one scenario (jit-compiled once per static configuration)."""
    return run_jit(inputs_for(sc, params), sc, progress)


def simulate_batch(
    scenarios: Scenario, params: ArmParams | None = None, progress: bool = False
) -> Trajectory:
    """Run a batch: every leaf of `scenarios` carries a leading batch axis (see `tile`).

    One compiled, vmapped rollout; a diverging member is flagged in its own row and leaves the
    others untouched.
    """
    return run_batch_jit(inputs_for(scenarios, params), scenarios, progress)


def tile(sc: Scenario, n: int) -> Scenario:
    """Broadcast every leaf of `sc` to a leading batch axis of size n (then `.replace` fields)."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), sc)


def stack(scenarios: list[Scenario]) -> Scenario:
    """Stack scenarios of one static configuration into a batch."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *scenarios)

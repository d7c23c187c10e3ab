"""Rollouts of the closed loop: one `lax.scan` per rollout, jit-compiled and batched.

The step itself is `rcm_jax.loop.step.control_step`; the physics backends (`model`, `mjx`) are in
`rcm_jax.loop.physics`. This module runs the step over a horizon (`rollout`), caches the
constants every rollout needs (default parameters, the simulated arm of the caller's parameters
and its MJX model), and compiles `simulate` / `simulate_batch`. The names of the step and physics
modules that users of a rollout need are re-exported here (`Trajectory`, `LoopState`, `Models`,
...).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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
    "simulated_arm",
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

    Args:
        models: the controller's arm, the simulated arm and its MJX model (`Models`; any
            ArmParams pytrees, traced ones included: differentiate with respect to either arm).
        sc: one `Scenario` (vmap `rollout` over a batch of them).
    Returns:
        the `Trajectory` of S = sc.n_steps / sc.log_every samples (leaves (S, ...)).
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
    """The constraint-free MJX model of the packaged MJCF (impl='jax', differentiable), in the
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
    """The packaged MJCF's physically consistent inertials {mass (7,) kg, com (7, 3) m,
    inertia (7, 3, 3) kg*m^2} as arrays of dtype `dtype_name`: the thesis table's consistent
    twin (`physically_consistent(lwr4plus())`, fitted once by `make mjcf`); cached."""
    from rcm_jax.loop.mjcf import read_inertials

    return {k: jnp.asarray(v, dtype_name) for k, v in read_inertials().items()}


def models_for(nominal: ArmParams, true: ArmParams, mjx_base, sc: Scenario) -> Models:
    """The nominal and the simulated arm of `sc`: `true` (see `SimInputs`) with the scenario's
    mismatch, and its MJX model with the scenario's timestep; traceable in sc's leaves."""
    mjx_model = mjx_model_for(sc, mjx_base) if sc.backend == "mjx" else None
    return Models(nominal, simulated_params(true, sc), mjx_model)


class SimInputs(NamedTuple):
    """The constants a rollout program takes besides the scenario (see `inputs_for`)."""

    nominal: ArmParams  # the controller's and the observer's model
    true: ArmParams  # the simulated arm before the scenario's mismatch: the nominal arm with
    #   physically consistent inertias and the same joint-space dynamics (`simulated_arm`)
    mjx_base: Any  # mjx.Model of `true` for backend 'mjx' (constraint free), else None


def run(inputs: SimInputs, sc: Scenario, progress: bool = False) -> Trajectory:
    """The rollout program that `simulate` compiles: pure in `inputs` and `sc` (vmap over sc)."""
    nominal, true, mjx_base = inputs
    return rollout(models_for(nominal, true, mjx_base, sc), sc, progress)


run_jit = jax.jit(run, static_argnums=2)
run_batch_jit = jax.jit(jax.vmap(run, in_axes=(None, 0, None)), static_argnums=2)


@_constant_cache(maxsize=4)
def default_params(dtype_name: str) -> ArmParams:
    """`lwr4plus()` in a dtype ('float32', 'float64'); cached."""
    from rcm_jax.core.params import lwr4plus

    return lwr4plus()


def _concrete(params: ArmParams, caller: str) -> dict[str, np.ndarray]:
    """The leaves of one arm's `params` as NumPy arrays; TypeError for traced ones, ValueError
    for a batch of arms or a wrong shape."""
    if not isinstance(params, ArmParams):
        raise TypeError(f"{caller}: params: expected an rcm_jax.ArmParams, got {type(params)!r}")
    out = {}
    for field in dataclasses.fields(ArmParams):
        leaf = getattr(params, field.name)
        try:
            out[field.name] = np.asarray(leaf)
        except jax.errors.TracerArrayConversionError as e:
            raise TypeError(
                f"{caller}: params.{field.name} is traced (params passed through jax.jit, grad "
                "or vmap): the simulated arm (its consistent inertias and its MJCF) is built "
                "from concrete parameters. Build the inputs outside the transformation, "
                "`inputs = rcm_jax.loop.sim.inputs_for(sc, params)`, and call "
                "`rcm_jax.loop.sim.run(inputs, sc)` inside it; to differentiate with respect "
                "to the arm, call `rcm_jax.rollout(Models(nominal, true), sc)` with both arms."
            ) from e
    table = default_params(str(jnp.zeros(()).dtype))
    for name in out:
        shape = np.shape(getattr(table, name))
        if out[name].shape != shape:
            raise ValueError(
                f"{caller}: params.{name}: expected shape {shape} (one arm), got "
                f"{out[name].shape}; simulate one arm per call (batch scenarios, not arms)"
            )
    return out


class _Arm(NamedTuple):
    true: ArmParams
    mjx_base: Any


_ARMS: dict[tuple, _Arm] = {}  # (content digest, dtype, backend) -> the simulated arm; per process
_MAX_ARMS = 8


def simulated_arm(params: ArmParams, backend: str = "model", caller: str = "simulate") -> _Arm:
    """The simulated arm of nominal parameters `params` (concrete, one arm): `(true, mjx_base)`.

    `true` has every field of `params` (kinematics, friction, limits, gravity, base) and
    physically consistent inertias with the joint-space dynamics of `params`:
    - the thesis table (`lwr4plus()`, any dtype): the packaged MJCF's inertials, its fitted
      consistent twin;
    - parameters whose inertias are consistent already: `params` itself;
    - any other: `physically_consistent(params)`, fitted in float64 (about 10 s, once per
      process for each distinct parameter set).
    `mjx_base` (backend 'mjx' only, else None) is the constraint-free MJX model of `true`: the
    packaged MJCF for the table, otherwise an MJCF written from `true` (`mjcf_xml`).
    """
    values = _concrete(params, caller)
    dtype = str(values["mass"].dtype)
    digest = hashlib.sha256()
    for name, v in values.items():
        digest.update(f"{name}:{v.dtype}:{v.shape}".encode() + v.tobytes())
    key = (digest.hexdigest(), dtype, backend)
    if key not in _ARMS:
        with jax.ensure_compile_time_eval():
            arm = _build_arm(values, dtype, backend)
        if len(_ARMS) >= _MAX_ARMS:
            _ARMS.pop(next(iter(_ARMS)))
        _ARMS[key] = arm
    return _ARMS[key]


def _build_arm(values: dict[str, np.ndarray], dtype: str, backend: str) -> _Arm:
    from rcm_jax.core.params import inertia_consistency

    params = ArmParams(**{k: jnp.asarray(v, dtype) for k, v in values.items()})
    table = default_params(dtype)
    if all(np.array_equal(values[k], np.asarray(getattr(table, k))) for k in values):
        true = params.replace(**consistent_inertials(dtype))
        return _Arm(true, base_mjx_model_of(dtype) if backend == "mjx" else None)
    with jax.enable_x64(True):
        p64 = ArmParams(**{k: jnp.asarray(v, "float64") for k, v in values.items()})
        if all(r.consistent for r in inertia_consistency(p64, tol=1e-9)):
            true64 = p64
        else:
            from rcm_jax.core.identification import physically_consistent

            true64 = physically_consistent(p64)
        text = None
        if backend == "mjx":
            from rcm_jax.loop.mjcf import mjcf_xml

            text = mjcf_xml(true64)
        true64 = {k: np.asarray(getattr(true64, k)) for k in ("mass", "com", "inertia")}
    true = params.replace(**{k: jnp.asarray(v, dtype) for k, v in true64.items()})
    if text is None:
        return _Arm(true, None)
    import mujoco
    from mujoco import mjx

    from rcm_jax.loop.mjcf import free_constraints

    model = free_constraints(mujoco.MjModel.from_xml_string(text))
    return _Arm(true, mjx.put_model(model, impl="jax"))


def inputs_for(sc: Scenario, params: ArmParams | None = None) -> SimInputs:
    """The constants of `run` for `sc`: `params` (default: the thesis table, `lwr4plus()`) as the
    controller's and observer's model, the simulated arm built from the same `params`
    (`simulated_arm`: their kinematics and joint-space dynamics, consistent inertias), and, for
    `sc.backend == 'mjx'`, that arm's MJX model. Never a mixture of the caller's arm and the
    packaged MJCF."""
    nominal = default_params(str(jnp.zeros(()).dtype)) if params is None else params
    arm = simulated_arm(nominal, sc.backend, caller="inputs_for")
    return SimInputs(nominal, arm.true, arm.mjx_base)


def simulate(sc: Scenario, params: ArmParams | None = None, progress: bool = False) -> Trajectory:
    """Run one scenario in closed loop (compiled once per static configuration and shape).

    Args:
        sc: the `Scenario` (one run: no batch axis; see `simulate_batch`).
        params: the arm, one `ArmParams` with concrete values (default: the thesis table). It is
            the controller's and observer's model and, with physically consistent inertias of
            the same joint-space dynamics, the simulated arm of both backends (kinematics,
            dynamics, friction, gravity, base; see `simulated_arm`). Traced params are refused
            (TypeError): call `run(inputs_for(sc, params), sc)` or `rollout` instead.
        progress: send about 50 progress updates to `rcm_jax.loop.progress`.
    Returns:
        the `Trajectory`, every `sc.log_every`-th control step: leading axis S = n_steps /
        log_every samples (world frame, SI units; see `Trajectory`).
    """
    return run_jit(inputs_for(sc, params), sc, progress)


def simulate_batch(
    scenarios: Scenario, params: ArmParams | None = None, progress: bool = False
) -> Trajectory:
    """Run a batch: every leaf of `scenarios` carries a leading batch axis B (see `tile`,
    `stack`); one arm `params` for all (as in `simulate`).

    One compiled, vmapped rollout; a diverging member is flagged in its own row and leaves the
    others untouched. Returns a `Trajectory` whose leaves have shape (B, S, ...).
    """
    return run_batch_jit(inputs_for(scenarios, params), scenarios, progress)


def tile(sc: Scenario, n: int) -> Scenario:
    """Broadcast every leaf of `sc` to a leading batch axis of size n (then `.replace` fields)."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), sc)


def stack(scenarios: list[Scenario]) -> Scenario:
    """Stack scenarios of one static configuration into a batch."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *scenarios)

"""Sweep execution: the compiled chunk program (the members' rollouts and their metrics), its
batch sharded over the local devices and padded to one size, so that all chunks of a sweep reuse
one compiled program; `default_chunk` sizes chunks from a memory budget.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import numpy as np

from rcm_jax.apps.sweep.spec import Sweep
from rcm_jax.core.params import ArmParams, lwr4plus
from rcm_jax.loop import metrics, sim
from rcm_jax.loop.arm import simulated_arm
from rcm_jax.loop.scenario import Scenario, scenario_from_config


def chunk_program(nominal, true, mjx_base, batch, trace_idx, traces, q_min, q_max):
    """(Metrics of each member, {trace: (B, T, ...) kept samples}) of a batch of scenarios.

    nominal: the controller's ArmParams; true, mjx_base: see `sim.SimInputs`; batch: a
    Scenario with a leading batch axis B; trace_idx: (T,) int, logged samples kept as traces;
    traces: names of Trajectory fields (static); q_min, q_max: (7,) rad joint limits."""
    traj = sim.run_batch(sim.SimInputs(nominal, true, mjx_base), batch, True)
    m = metrics.batch_metrics(traj, batch, q_min, q_max)
    kept = {name: getattr(traj, name)[:, trace_idx] for name in traces}
    return m, kept


chunk_jit = sim.compiled(chunk_program, static_argnames=("traces",))


def trace_indices(sweep: Sweep) -> np.ndarray:
    """(T,) int: the logged samples kept as traces, `sweep.trace_points` spread evenly."""
    tim = sweep.base["timing"]
    n_samples = round(tim["duration"] / tim["dt"]) // tim["log_every"]
    return np.unique(
        np.linspace(0, n_samples - 1, min(sweep.trace_points, n_samples)).round().astype(int)
    )


def shard(batch, sharding):
    """Place a host batch along the local device mesh's batch axis, shard by shard."""
    return jax.tree_util.tree_map(
        lambda x: jax.make_array_from_callback(x.shape, sharding, lambda i, x=x: x[i]), batch
    )


class ChunkInputs(NamedTuple):
    """What every chunk of one sweep shares."""

    nominal: ArmParams  # the controller's model
    true: ArmParams  # the simulated arm before the mismatch (`sim.SimInputs`)
    mjx_base: Any  # its MJX model, or None for the model backend
    trace_idx: np.ndarray  # (T,) int, logged samples kept as traces
    traces: tuple[str, ...]  # Trajectory fields kept
    batch: int  # members per compiled call: the chunk size rounded up to the devices
    sharding: Any  # NamedSharding of the batch axis, or None on one device


def chunk_inputs(sweep: Sweep, size: int, n_devices: int) -> ChunkInputs:
    """The shared inputs of chunks of `size` members over `n_devices` of this process's devices
    (a 1-D mesh "batch" of the first `n_devices`; in a group each process runs its own chunks,
    `rcm_jax.apps.sweep.runner`)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    nominal = lwr4plus()
    arm = simulated_arm(nominal, sweep.base["sim"]["backend"], caller="sweep")
    mesh = Mesh(np.array(jax.local_devices()[:n_devices]), ("batch",))
    return ChunkInputs(
        nominal=nominal,
        true=arm.true,
        mjx_base=arm.mjx_base,
        trace_idx=trace_indices(sweep),
        traces=sweep.traces,
        batch=int(math.ceil(size / n_devices) * n_devices),
        sharding=NamedSharding(mesh, PartitionSpec("batch")) if n_devices > 1 else None,
    )


def run_chunk(inputs: ChunkInputs, members: list[Scenario]):
    """(Metrics with NumPy leaves (M, ...), {trace: (M, T, ...)}) of the M `members`: padded to
    `inputs.batch` with copies of the last one, run as one compiled call, the padding dropped."""
    k = len(members)
    padded = members + [members[-1]] * (inputs.batch - k)
    batch = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *padded)
    if inputs.sharding is not None:
        batch = shard(batch, inputs.sharding)
    arms = (inputs.nominal, inputs.true, inputs.mjx_base)
    limits = (inputs.nominal.q_min, inputs.nominal.q_max)
    m, kept = jax.tree_util.tree_map(
        np.asarray, chunk_jit(*arms, batch, inputs.trace_idx, inputs.traces, *limits)
    )
    m = jax.tree_util.tree_map(lambda x: x[:k], m)
    return m, {name: v[:k] for name, v in kept.items()}


def per_member_bytes(base: dict) -> float:
    """Device bytes one member of the base scenario `base` (a validated config) needs: its
    Trajectory (shapes from `jax.eval_shape` of the rollout: traced, not run; 4 bytes an
    element, as float32, the bool flags counted as words too) three times over: the
    trajectory, its metrics pass and the transfer buffers."""
    one = sim.tile(scenario_from_config(base), 1)
    shapes = jax.eval_shape(sim.run_batch, sim.inputs_for(one), one)
    words = sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(shapes))
    return 4.0 * words * 3


def default_chunk(sweep: Sweep, n_devices: int) -> int:
    """Members per chunk: sweep.chunk when given, else what fits sweep.memory_mb (a multiple
    of the device count). Chunks are padded to a multiple of the device count when run, so an
    explicit chunk size (and the store) does not depend on the devices."""
    if sweep.chunk:
        return min(sweep.chunk, sweep.n_members)
    c = int(sweep.memory_mb * 1e6 / per_member_bytes(sweep.base))
    c = max(n_devices, min(c, 4096 * n_devices)) // n_devices * n_devices
    return min(c, sweep.n_members)

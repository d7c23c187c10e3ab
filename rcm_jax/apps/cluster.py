"""Several processes for one sweep or one tuning run, on JAX's distributed runtime
(`jax.distributed`): how a process joins its group, and the few collective steps they share.

A process finds its group from, in this order (`join`):

1. explicit settings: `--coordinator HOST:PORT --num-processes N --process-id I` on the command
   line, or the environment variables `RCM_JAX_COORDINATOR`, `RCM_JAX_NUM_PROCESSES`,
   `RCM_JAX_PROCESS_ID` (a flag wins over its variable). Process 0 serves the coordinator at
   HOST:PORT; HOST must be reachable from every process (localhost for one host).
2. otherwise a cluster that JAX's runtime detects on its own (`jax.distributed.initialize()`
   without arguments: SLURM, Open MPI, Kubernetes/GKE, Cloud TPU ...).

It must join before the process's first JAX computation starts XLA's backend, which is why
`rcm-jax` joins right after parsing its arguments. `RCM_JAX_JOIN_TIMEOUT_S` (default 300) bounds
the wait for the other processes.

What the group is used for differs: a sweep's processes agree on the store once and then leave
the group (`leave`), each running its own chunks (`rcm_jax.apps.sweep.runner`), so that a
process that dies takes no other with it; a tuning run's processes stay in it, as one program
over a batch sharded across all their devices (`global_batch`, `replicated`), so that the loss
and its gradient are the means over the union of their members.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from rcm_jax.loop.inputs import InputError

ENV = {
    "coordinator": "RCM_JAX_COORDINATOR",
    "num_processes": "RCM_JAX_NUM_PROCESSES",
    "process_id": "RCM_JAX_PROCESS_ID",
}
FLAGS = {"coordinator": "--coordinator", "num_processes": "--num-processes"}
FLAGS["process_id"] = "--process-id"


def settings(coordinator=None, num_processes=None, process_id=None) -> dict:
    """{coordinator, num_processes, process_id} from the arguments, else their environment
    variables; each None where neither gives it. InputError naming the flag or variable for a
    value of the wrong kind."""
    given = dict(coordinator=coordinator, num_processes=num_processes, process_id=process_id)
    out = {}
    for key, value in given.items():
        source = FLAGS[key]
        if value is None and os.environ.get(ENV[key], "").strip():
            value, source = os.environ[ENV[key]].strip(), ENV[key]
        if value is not None and key != "coordinator":
            try:
                value = int(value)
            except (TypeError, ValueError):
                raise InputError(f"{source}: expected an integer, got {value!r}") from None
        out[key] = value
    if out["coordinator"] is not None:
        host, _, port = str(out["coordinator"]).rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise InputError(
                f"{FLAGS['coordinator']}: expected HOST:PORT, got {out['coordinator']!r}"
            )
    n, i = out["num_processes"], out["process_id"]
    if n is not None and n < 1:
        raise InputError(f"{FLAGS['num_processes']}: expected an integer >= 1, got {n}")
    if n is not None and i is not None and not 0 <= i < n:
        raise InputError(f"{FLAGS['process_id']}: expected 0 <= id < {n}, got {i}")
    return out


def requested(flag: bool = False, **given) -> bool:
    """Whether a group is asked for: `flag`, or any setting given or in the environment."""
    return flag or any(v is not None for v in settings(**given).values())


def join(what: str = "--distributed", **given) -> tuple[int, int]:
    """Join the process group (see the module docstring) unless this process is in one already;
    returns (this process's index, the number of processes).

    `what` names the request in the errors: one line (InputError) when no group is found,
    when a setting is missing or wrong, when JAX had already started before the call, or when
    the others did not come within the join timeout."""
    if jax.distributed.is_initialized():
        return jax.process_index(), jax.process_count()
    s = settings(**given)
    explicit = {k: v for k, v in s.items() if v is not None}
    if explicit and len(explicit) < 3:
        missing = [f"{FLAGS[k]} (or {ENV[k]})" for k in s if k not in explicit]
        raise InputError(f"{what}: the process group also needs {' and '.join(missing)}")
    timeout = os.environ.get("RCM_JAX_JOIN_TIMEOUT_S", "300")
    if not timeout.isdigit() or int(timeout) < 1:
        raise InputError(f"RCM_JAX_JOIN_TIMEOUT_S: expected whole seconds >= 1, got {timeout!r}")
    try:
        jax.distributed.initialize(
            coordinator_address=explicit.get("coordinator"),
            num_processes=explicit.get("num_processes"),
            process_id=explicit.get("process_id"),
            initialization_timeout=int(timeout),
        )
    except ValueError as err:  # JAX found no cluster and was given no coordinator
        raise InputError(
            f"{what}: no process group found ({err}); give --coordinator HOST:PORT "
            "--num-processes N --process-id I (or RCM_JAX_COORDINATOR, RCM_JAX_NUM_PROCESSES, "
            "RCM_JAX_PROCESS_ID), or run under a scheduler JAX detects (SLURM, Open MPI)"
        ) from None
    except RuntimeError as err:
        text = " ".join(str(err).split())
        if "before any JAX" in text:
            text = (
                "JAX's backend had started before this process could join its group; join "
                "first (rcm_jax.apps.cluster.join() before any JAX computation)"
            )
        elif "DEADLINE_EXCEEDED" in text or "timed out" in text.lower():
            text = (
                f"the group at {s['coordinator'] or 'the detected coordinator'} did not "
                f"gather within {timeout} s (RCM_JAX_JOIN_TIMEOUT_S): start all "
                f"{s['num_processes'] or 'N'} processes, process 0 first"
            )
        raise InputError(f"{what}: {text[:400]}") from None
    return jax.process_index(), jax.process_count()


def leave() -> None:
    """Leave the process group (all its processes call this together): the processes go on
    alone, each on its local devices, and one that dies later stops no other."""
    if jax.distributed.is_initialized() and jax.process_count() > 1:
        jax.distributed.shutdown()


def wait_for_all(name: str) -> None:
    """Return when every process of the group has reached this point (no-op alone)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def broadcast(tree):
    """Process 0's values of `tree` (NumPy arrays of equal shapes on every process) on every
    process; `tree` itself when alone."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    got = multihost_utils.broadcast_one_to_all(tree)
    return jax.tree_util.tree_map(np.asarray, got)


def _placed(tree, spec):
    """`tree`'s leaves (host values, the same on every process) as arrays laid out by the
    PartitionSpec `spec` over every device of the group, built shard by shard."""
    from jax.sharding import Mesh, NamedSharding

    sharding = NamedSharding(Mesh(np.array(jax.devices()), ("batch",)), spec)
    return jax.tree_util.tree_map(
        lambda x: jax.make_array_from_callback(
            np.shape(x), sharding, lambda i, x=np.asarray(x): x[i]
        ),
        tree,
    )


def global_batch(batch, what: str):
    """`batch` (a pytree whose leaves carry the leading member axis, the same on every process)
    as arrays sharded along that axis over every device of the group; `batch` unchanged on one
    device. InputError naming `what` unless the members divide evenly over the devices (padding
    would change the mean)."""
    n_dev = jax.device_count()
    if n_dev == 1:
        return batch
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    if n % n_dev:
        raise InputError(
            f"{what}: expected a multiple of the {n_dev} devices of the "
            f"{jax.process_count()} processes, got {n}"
        )
    from jax.sharding import PartitionSpec

    return _placed(batch, PartitionSpec("batch"))


def replicated(tree):
    """`tree`'s arrays held whole on every device of the group (what a program over a
    `global_batch` takes beside it); `tree` unchanged on one device."""
    if jax.device_count() == 1:
        return tree
    from jax.sharding import PartitionSpec

    return _placed(tree, PartitionSpec())

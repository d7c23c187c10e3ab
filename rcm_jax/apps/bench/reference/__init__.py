"""CPU references of `rcm-jax bench`, run in the same process and on the same host as rcm_jax:
Pinocchio and MuJoCo C kernels (`kernels`), and the closed loop with MuJoCo C physics and NumPy
control (`spec` reads a Scenario batch, `loop` runs it, `run` splits it over processes, compares
it with rcm_jax and times it). Float64 throughout; the table is read without rcm_jax's kernels
(`data`).

It reproduces the bench scenario, not every `Scenario` feature: encoder noise, velocity by
differences, reaction, trocar contact, model mismatch and unmodelled friction are rejected with a
ValueError naming the field (`spec.UNSUPPORTED`).
"""

from rcm_jax.apps.bench.reference.data import mjcf_model, random_states, table_float64
from rcm_jax.apps.bench.reference.kernels import (
    kernel_references,
    mujoco_kernels,
    pinocchio_kernels,
    pinocchio_model,
    require_pinocchio,
)
from rcm_jax.apps.bench.reference.loop import ReferenceArm, force_at, rcm_law, rollout_members
from rcm_jax.apps.bench.reference.run import (
    compare,
    reference_rollout,
    reference_throughput,
    run_members,
)
from rcm_jax.apps.bench.reference.spec import (
    LOOP_LEAVES,
    OUTSIDE_THE_LOOP,
    UNSUPPORTED,
    leaf_paths,
    member_specs,
)

__all__ = [
    "LOOP_LEAVES",
    "OUTSIDE_THE_LOOP",
    "UNSUPPORTED",
    "ReferenceArm",
    "compare",
    "force_at",
    "kernel_references",
    "leaf_paths",
    "member_specs",
    "mjcf_model",
    "mujoco_kernels",
    "pinocchio_kernels",
    "pinocchio_model",
    "random_states",
    "rcm_law",
    "reference_rollout",
    "reference_throughput",
    "require_pinocchio",
    "rollout_members",
    "run_members",
    "table_float64",
]

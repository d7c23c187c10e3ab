"""`rcm-jax bench`: rcm_jax's throughputs measured side by side with Pinocchio and MuJoCo C in
one process on one host, and where the time goes.

Modules, each one idea: `members` (the bench scenario), `timing`, `host` (cores, process pool),
`xla_program` (XLA's cost and memory analysis, the HLO instruction table), `trace` (profiler
traces), the rows `rollouts`, `kernels`, `profiling`, `compile_time`, the CPU references
`reference` (kernels, and the closed loop in NumPy + MuJoCo C), `report` (tables and target
verdicts) and the driver `suite` (`run_bench`).
"""

from rcm_jax.apps.bench.compile_time import time_to_first_result
from rcm_jax.apps.bench.host import cpu_count, process_pool
from rcm_jax.apps.bench.kernels import KERNELS, kernel_fns, kernel_program, kernel_throughput
from rcm_jax.apps.bench.members import thesis_members
from rcm_jax.apps.bench.profiling import (
    grad_profile,
    kernel_profile,
    rollout_profile,
    step_cost_alone,
)
from rcm_jax.apps.bench.reference import (
    compare,
    kernel_references,
    member_specs,
    random_states,
    reference_rollout,
    reference_throughput,
)
from rcm_jax.apps.bench.report import device_line, format_table, targets
from rcm_jax.apps.bench.rollouts import gradient_throughput, rollout_throughput
from rcm_jax.apps.bench.suite import PARTS, run_bench
from rcm_jax.apps.bench.timing import median_s, timed

__all__ = [
    "KERNELS",
    "PARTS",
    "compare",
    "cpu_count",
    "device_line",
    "format_table",
    "gradient_throughput",
    "kernel_fns",
    "kernel_profile",
    "kernel_program",
    "kernel_references",
    "kernel_throughput",
    "median_s",
    "member_specs",
    "process_pool",
    "random_states",
    "reference_rollout",
    "reference_throughput",
    "rollout_profile",
    "grad_profile",
    "rollout_throughput",
    "run_bench",
    "step_cost_alone",
    "targets",
    "thesis_members",
    "time_to_first_result",
    "timed",
]

"""`rcm-jax sweep <file.toml>`: batch parameter sweeps with a resumable result store.

A sweep file names a base scenario and the scenario fields to vary:

    [sweep]
    name = "observer_bandwidth"   # results/<name>/ unless --out; default: the file's stem
    mode = "grid"                 # grid (outer product) | random (seeded draws) | list (zipped)
    samples = 64                  # random mode: number of parameter points
    repeat = 1                    # members per point, differing only in their noise seed
    seed = 0                      # member i's seeds come from fold_in(key(seed), i)
    chunk = 0                     # members per compiled call (0: sized from horizon and stride)
    memory_mb = 1024              # budget for one chunk's device arrays, sets the default chunk
    traces = ["f_ext", "f_hat"]   # per-member trajectory fields kept for plots (NPZ)
    trace_points = 200            # samples kept per trace (strided)
    distributed = false           # join a process group first (rcm_jax.apps.cluster)

    [scenario]                    # the base scenario: the sections of a scenario file
    timing = { duration = 12.0 }

    [vary."observer.K_0"]         # any scenario field "section.key"
    values = [2.0, 5.0, 10.0]     # a number broadcasts over a vector field (K_0: 7 joints)
    [vary."force.frequency"]
    range = [0.1, 5.0]            # with n (grid) or drawn (random)
    n = 8
    scale = "log"                 # or "linear"

    [[plot]]                      # figures `rcm-jax plot` draws from the store
    kind = "heatmap"              # heatmap (x, y, metric) | line (x, metric, group)
    x = "force.frequency"
    y = "observer.K_0"
    metric = "estimation_rms_rel"
    overlay = "first_order_error" # analytic K0/(s+K0) prediction: first_order_error | _lag

Execution: members run in chunks, each one compiled batched rollout (plus metrics) whose batch
axis is sharded over the process's local devices (`jax.sharding`; several processes take
turns at the chunks, `rcm_jax.apps.sweep.runner`); the last chunk is padded, so every chunk
reuses one compiled program. Results depend neither on the chunk size nor on the device count:
each member's seeds derive from its index alone.

Store (`results/<name>/`): `sweep.toml` (the file as run), `meta.json` (file hash, versions,
device, git revision, seed, progress), `chunks/chunk_NNNNN.npz` (written atomically, one per
completed chunk, each with its own provenance and checksum), and, rebuilt from the chunks after
each one, `members.csv` (one row per member: index, varied values, every metric, diverged) and at
the end `arrays.npz` (traces). A rerun locks the store, skips the chunks it can trust, sets
damaged ones aside to recompute them, rebuilds meta.json from the chunks, and refuses a store
made by a different sweep file or by other code (the rules: `rcm_jax.apps.sweep.store`).

Modules, one idea each: `spec` (the sweep file and its parameter points), `members` (seeds and
member scenarios), `execute` (the compiled chunk program and its sharding), `store` (the result
files) and `runner` (the loop that ties them together); the text bar is
`rcm_jax.apps.terminal.SweepBar`.
"""

from rcm_jax.apps.sweep.execute import chunk_jit, chunk_program, default_chunk, per_member_bytes
from rcm_jax.apps.sweep.members import member_config, member_seeds
from rcm_jax.apps.sweep.runner import run_sweep
from rcm_jax.apps.sweep.spec import (
    METRIC_FIELDS,
    OVERLAYS,
    PLOT_KINDS,
    STATIC_FIELDS,
    TRACE_FIELDS,
    Axis,
    Sweep,
    load_sweep,
    metric_columns,
    points,
)
from rcm_jax.apps.sweep.store import read_table, store_sweep, write_arrays, write_table
from rcm_jax.apps.terminal import SweepBar as Progress

# the public names, by module: execute, members, runner, the bar, spec and store
__all__ = ["chunk_jit", "chunk_program", "default_chunk", "per_member_bytes"]
__all__ += ["member_config", "member_seeds", "run_sweep", "Progress"]
__all__ += ["METRIC_FIELDS", "OVERLAYS", "PLOT_KINDS", "STATIC_FIELDS", "TRACE_FIELDS"]
__all__ += ["Axis", "Sweep", "load_sweep", "metric_columns", "points"]
__all__ += ["read_table", "store_sweep", "write_arrays", "write_table"]

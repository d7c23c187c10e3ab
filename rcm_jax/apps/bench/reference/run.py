"""Running the closed-loop reference: members split over worker processes, the comparison with
an rcm_jax trajectory, and its throughput row of `rcm-jax bench` (part "reference")."""

from __future__ import annotations

import numpy as np

from rcm_jax.apps.bench.host import cpu_count, process_pool
from rcm_jax.apps.bench.members import thesis_members
from rcm_jax.apps.bench.reference.loop import rollout_members
from rcm_jax.apps.bench.reference.spec import member_specs
from rcm_jax.apps.bench.timing import median_s
from rcm_jax.loop import sim


def _split(spec: dict, parts: int) -> list[dict]:
    b = spec["q0"].shape[0]
    bounds = np.linspace(0, b, parts + 1).astype(int)
    return [
        {k: v[bounds[j] : bounds[j + 1]] for k, v in spec.items()}
        for j in range(parts)
        if bounds[j + 1] > bounds[j]
    ]


def _merge(outs: list[dict]) -> dict:
    merged = {"t": outs[0]["t"]}
    for k in outs[0]:
        if k != "t":
            merged[k] = np.concatenate([o[k] for o in outs], axis=0)
    return merged


def run_members(spec: dict, static: dict, n_steps: int, processes: int, pool=None) -> dict:
    """`loop.rollout_members` in this process (processes 1) or over `pool`'s workers, the
    members split into `processes` contiguous chunks."""
    if processes == 1:
        return rollout_members(spec, static, n_steps)
    futs = [pool.submit(rollout_members, c, static, n_steps) for c in _split(spec, processes)]
    return _merge([f.result() for f in futs])


def reference_rollout(
    scenario_batch, member_indices=None, n_steps: int | None = None, processes: int = 1
) -> dict:
    """The closed loop of `sim.control_step` with MuJoCo C physics and NumPy control, float64.

    Args:
        scenario_batch: a Scenario whose leaves carry a leading batch axis (`sim.tile`,
            `bench.thesis_members`), or a single Scenario.
        member_indices: the members to run (default all).
        n_steps: control periods to run (default the scenario's `n_steps`).
        processes: worker processes (members split into contiguous chunks).
    Returns:
        dict of NumPy arrays logged every `log_every` steps like `sim.Trajectory` (row s = the
        state at the start of step s * log_every and that step's estimates): t (S,) s; q, qd
        (b, S, 7); lam (b, S); f_ext, f_hat (b, S, 3) N world; residual, tau_cmd (b, S, 7) N*m.
    Raises:
        ValueError naming the scenario fields the reference does not support.
    """
    spec, static = member_specs(scenario_batch, member_indices)
    n_steps = static["n_steps"] if n_steps is None else int(n_steps)
    processes = max(1, min(int(processes), spec["q0"].shape[0]))
    if processes == 1:
        return run_members(spec, static, n_steps, 1)
    with process_pool(processes) as pool:
        return run_members(spec, static, n_steps, processes, pool)


def compare(reference: dict, traj, member_indices=None) -> dict:
    """Largest differences between a reference rollout and an rcm_jax `Trajectory` of a batch:
    dict(q_diff_max rad, qd_diff_max rad/s, f_hat_diff_max N, residual_diff_max N*m, samples)."""
    idx = slice(None) if member_indices is None else np.asarray(member_indices, int)
    S = reference["q"].shape[1]

    def diff(key, field):
        a = np.asarray(getattr(traj, field), np.float64)[idx, :S]
        return float(np.max(np.abs(a - reference[key])))

    return dict(
        q_diff_max=diff("q", "q"),
        qd_diff_max=diff("qd", "qd"),
        f_hat_diff_max=diff("f_hat", "f_hat"),
        residual_diff_max=diff("residual", "residual"),
        samples=S,
    )


def reference_throughput(
    n_members: int,
    duration: float,
    processes: int | None = None,
    repeats: int = 3,
    check: bool = False,
    backend: str = "model",
) -> dict:
    """Env-steps/s of `reference_rollout` on `bench.thesis_members(n_members, duration)`.

    processes: worker processes (default all cores; 1 runs in this process). The pool starts and
    each worker loads the model during an untimed first run; `run_s` is the median of `repeats`
    further runs. check: first run `sim.simulate_batch` on the same batch (backend, JAX's
    default dtype; reuses a compiled rollout of the same shape) and add its differences
    (`compare`) to the row.
    """
    processes = max(1, min(processes or cpu_count(), n_members))
    batch = thesis_members(n_members, duration, backend)
    spec, static = member_specs(batch)
    n_steps = static["n_steps"]
    extra = {}
    if check:
        traj = sim.simulate_batch(batch)
        ref = run_members(spec, static, n_steps, 1)
        extra = dict(check_backend=backend, check_dtype=str(batch.K_0.dtype), **compare(ref, traj))
    pool = process_pool(processes) if processes > 1 else None
    try:
        run_s = median_s(lambda: run_members(spec, static, n_steps, processes, pool), repeats)
    finally:
        if pool is not None:
            pool.shutdown()
    return dict(
        part="reference",
        impl="MuJoCo C + NumPy",
        batch=n_members,
        steps=n_steps,
        dtype="float64",
        threads=processes,
        run_s=run_s,
        env_steps_per_s=n_members * n_steps / run_s,
        **extra,
    )

"""Time to the first result (part "compile" of `rcm-jax bench`): tracing, compilation and run
of the demo's first rollouts, each in a fresh interpreter so that no cache helps.

With a baseline (`--baseline-rev REV` or `--baseline-src DIR`, as for the step-cost part), the
demo's closed-loop rollout of that older tree is timed too, in rounds that alternate with this
checkout's, each tree with the XLA flags its own package sets (what its `rcm-jax demo` ran
with): hosts differ by 2x from one machine to the next, and the ratio of the two medians is the
figure that compares across them."""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from rcm_jax.apps.runtime import XLA_CPU_FLAGS

_SNIPPET = """
import time, jax
t0 = time.perf_counter()
{body}
print("FIRST_RESULT_S", time.perf_counter() - t0)
"""
CLOSED_LOOP = "demo closed-loop rollout (model backend, 10 s)"
_CLOSED_LOOP_BODY = (
    "sc = make_scenario({'force': {'kind': 'sine', 'amplitude': 2.0}, 'timing': "
    "{'duration': 10.0}})\njax.block_until_ready(sim.simulate(sc))"
)
# rollout: (imports, run before the clock starts; body, timed)
BODIES = {
    # the program of `rcm_jax.apps.experiments.run_kinematic`
    "demo kinematic rollout (first figure of make demo)": (
        "from rcm_jax.core.params import lwr4plus, thesis_scenario_table\n"
        "from rcm_jax.core.rcm import ControlOptions\n"
        "from rcm_jax.loop.kinematic_sim import simulate_kinematic, thesis_kinematic_scenario\n",
        "p = lwr4plus(); sc = thesis_kinematic_scenario(p, thesis_scenario_table(), "
        "K_range=5.0)\n"
        "f = jax.jit(simulate_kinematic, static_argnames=('n_steps', 'log_every', 'options', "
        "'bound_lambda'))\n"
        "jax.block_until_ready(f(p, sc.gains, sc.q0, sc.lam0, sc.schedule, sc.dt, sc.n_steps, 1, "
        "ControlOptions(), True))",
    ),
    CLOSED_LOOP: (
        "from rcm_jax.loop import sim\nfrom rcm_jax.loop.scenario import make_scenario\n",
        _CLOSED_LOOP_BODY,
    ),
}
# The closed loop of an older tree: the layered package (this one) or the flat one before it
# (rcm_jax 0.1: `rcm_jax.sim`, `rcm_jax.scenario`; it set XLA's CPU flags when imported). The
# modules must come from that tree, not from an editable install of this checkout.
_BASELINE_IMPORTS = """import os, rcm_jax
tree = os.path.dirname(os.path.abspath(rcm_jax.__file__))
if os.path.isdir(os.path.join(tree, "loop")):
    from rcm_jax.apps.runtime import configure_xla_cpu
    configure_xla_cpu()  # what that tree's `rcm-jax demo` does first
    from rcm_jax.loop import sim
    from rcm_jax.loop.scenario import make_scenario
else:
    from rcm_jax import sim
    from rcm_jax.scenario import make_scenario
if not os.path.abspath(sim.__file__).startswith(tree + os.sep):
    raise SystemExit(f"rcm_jax.sim came from {sim.__file__}, not from {tree}")
print("TREE", tree)
"""


def fresh_env() -> dict[str, str]:
    """This process's environment without a persistent compilation cache (one set in
    `JAX_COMPILATION_CACHE_DIR` would serve the compiled program from disk)."""
    return {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}


def baseline_env(tree: Path) -> dict[str, str]:
    """`fresh_env()` for an older tree: its `rcm_jax/` first on the path, and `XLA_FLAGS`
    without the flags this package sets (`XLA_CPU_FLAGS`), so that the tree runs with those of
    its own package."""
    env = fresh_env()
    ours = {f.split("=")[0] for f in XLA_CPU_FLAGS}
    kept = [f for f in env.get("XLA_FLAGS", "").split() if f.split("=")[0] not in ours]
    env["XLA_FLAGS"] = " ".join(kept)
    env["PYTHONPATH"] = os.pathsep.join([str(tree), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _first_result(code: str, env: dict[str, str], name: str, expect: Path | None = None) -> float:
    """Seconds to the first result printed by `code` run in a fresh interpreter."""
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
        cwd=tempfile.gettempdir() if expect is not None else None,  # no checkout shadows the tree
    )
    value, tree = None, None
    for line in out.stdout.splitlines():
        if line.startswith("FIRST_RESULT_S"):
            value = float(line.split()[1])
        elif line.startswith("TREE "):
            tree = line[5:]
    if value is None:
        raise RuntimeError(f"bench compile: {name} failed:\n{out.stderr[-2000:]}")
    if expect is not None and Path(tree or "").resolve() != (expect / "rcm_jax").resolve():
        raise RuntimeError(f"bench compile: {name} imported rcm_jax from {tree}, not {expect}")
    return value


def time_to_first_result(repeats: int = 1, baseline: tuple[str, Path] | None = None) -> list[dict]:
    """Wall time from a fresh interpreter (imports excluded) to the first demo rollout's result:
    tracing + compilation + run, each in its own subprocess so no cache helps; the median of
    `repeats` rounds. `baseline`: (label, folder holding an older `rcm_jax/` and `mjcf/`), whose
    closed-loop rollout runs in each round after this checkout's. Rows: part, code, rollout,
    first_result_s (median), runs, min_s, max_s."""
    if repeats < 1:
        raise ValueError(f"--first-result-repeats: expected at least 1, got {repeats}")
    runs: dict[tuple[str, str], list[float]] = {}
    for _ in range(repeats):
        for name, (imports, body) in BODIES.items():
            code = "import rcm_jax, jax.numpy\n" + imports + _SNIPPET.format(body=body)
            runs.setdefault(("this checkout", name), []).append(
                _first_result(code, fresh_env(), name)
            )
        if baseline is not None:
            label, tree = baseline
            code = _BASELINE_IMPORTS + _SNIPPET.format(body=_CLOSED_LOOP_BODY)
            runs.setdefault((label, CLOSED_LOOP), []).append(
                _first_result(code, baseline_env(tree), f"{label}: {CLOSED_LOOP}", tree)
            )
    return [
        dict(
            part="compile",
            code=code,
            rollout=name,
            first_result_s=statistics.median(values),
            runs=len(values),
            min_s=min(values),
            max_s=max(values),
        )
        for (code, name), values in runs.items()
    ]

"""XLA's cost analysis of one closed-loop control step, of this checkout and of an older revision.

The program is the one `rollout_profile` times: one control step of the thesis members, vmapped
over the batch, each backend. Three counts per member-step: of the program as traced (the
StableHLO that JAX hands to XLA: what the Python code asks for); as compiled on its own (after
XLA's passes, among them common-subexpression elimination, which merges identical computations
of one input: on the CPU it merged 0.1's repeated kinematics there); and as compiled in the body
of a `lax.scan`, as a rollout runs it (XLA's cost analysis counts a loop body once), where the
same passes left 0.1's repeated kinematics in place (measured: 159 dot ops against 106). The
older revision (`--baseline-rev REV`, a git revision of this checkout, or `--baseline-src DIR`, a
folder holding an older `rcm_jax/` and `mjcf/`, e.g. a `git archive` of them carried to a machine
without the repository) is measured by the same code in a fresh interpreter, so both rows come
from one run on one host, with the same XLA flags.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

# Runs in a fresh interpreter, for this checkout or an older tree on PYTHONPATH. It knows the
# layered package and the flat one that preceded it (rcm_jax 0.1: `rcm_jax.sim`,
# `rcm_jax.bench`, which set XLA's CPU flags when imported and named its rollout inputs
# `sim._inputs`).
_SNIPPET = r"""
import json, sys
import os
n, backends, with_fast = int(sys.argv[1]), sys.argv[2].split(","), sys.argv[3] == "1"
import rcm_jax
tree = os.path.dirname(os.path.abspath(rcm_jax.__file__))
# the layout of the tree that was imported (a module missing from an older tree must not be
# found elsewhere, e.g. through an editable install of this checkout)
if os.path.isdir(os.path.join(tree, "loop")):
    from rcm_jax.apps.runtime import configure_xla_cpu
    configure_xla_cpu()  # 0.1 set the flags when imported
import jax
if os.path.isdir(os.path.join(tree, "loop")):
    from rcm_jax.apps.bench.members import thesis_members
    from rcm_jax.loop import sim
    inputs_for = sim.inputs_for
else:
    from rcm_jax import sim
    from rcm_jax.bench import thesis_members
    inputs_for = lambda batch: sim._inputs(batch, None)
for module in (sim, sys.modules[thesis_members.__module__]):
    if not os.path.abspath(module.__file__).startswith(tree + os.sep):
        raise SystemExit(f"{module.__name__} came from {module.__file__}, not from {tree}")
def cost(program):
    c = program.cost_analysis()  # None where the backend gives none (a GPU's traced program)
    c = c[0] if isinstance(c, list) else c
    if not c:
        return None, None
    return float(c["flops"]) / n, float(c["bytes accessed"]) / n
rows = []
for backend in backends:
    batch = thesis_members(n, 0.01, backend)
    inputs = inputs_for(batch)
    def init(sc):
        return sim.init_state(sim.models_for(*inputs, sc), sc)
    def step(sc, s):
        return sim.control_step(sim.models_for(*inputs, sc), sc, s)
    def in_scan(sc, s):  # the step as a rollout runs it: the body of a loop (2 trips)
        def body(s, _):
            s, row = step(sc, s)
            return s, row
        return jax.lax.scan(body, s, None, length=2)
    def unlogged(sc, s):  # the 9 of 10 steps a rollout does not log: the row is dead code
        return jax.lax.scan(lambda s, _: (step(sc, s)[0], None), s, None, length=2)[0]
    state = jax.jit(jax.vmap(init))(batch)
    lowered = jax.jit(jax.vmap(step)).lower(batch, state)
    looped = jax.jit(jax.vmap(in_scan)).lower(batch, state).compile()
    quiet = jax.jit(jax.vmap(unlogged)).lower(batch, state).compile()
    rows.append(dict(backend=backend, traced=cost(lowered), alone=cost(lowered.compile()),
                     in_scan=cost(looped), unlogged=cost(quiet),
                     sines=lowered.as_text().count("stablehlo.sine")))
    if with_fast and backend == "model" and os.path.isfile(os.path.join(tree, "loop",
                                                                       "fast_step.py")):
        # the fast path of batched model rollouts: the scalar step, the batch axis last
        from rcm_jax.loop.fast_step import fast_control_step
        last = lambda x: jax.numpy.moveaxis(x, 0, -1)
        bt, st = jax.tree_util.tree_map(last, (batch, state))
        fast = jax.vmap(lambda sc, s: fast_control_step(sim.models_for(*inputs, sc), sc, s),
                        in_axes=-1, out_axes=-1)
        lowered = jax.jit(fast).lower(bt, st)
        looped = jax.jit(lambda b, s: jax.lax.scan(lambda s, _: fast(b, s), s, None,
                                                   length=2)).lower(bt, st).compile()
        quiet = jax.jit(lambda b, s: jax.lax.scan(lambda s, _: (fast(b, s)[0], None), s, None,
                                                  length=2)[0]).lower(bt, st).compile()
        rows.append(dict(backend="model, fast step (scalar, batch last)", traced=cost(lowered),
                         alone=cost(lowered.compile()), in_scan=cost(looped),
                         unlogged=cost(quiet), sines=lowered.as_text().count("stablehlo.sine")))
version = getattr(rcm_jax, "__version__", "?")
print("RESULT " + json.dumps(dict(version=version, tree=tree, rows=rows)))
"""


def _source_tree(rev: str, dest: Path) -> Path:
    """`rcm_jax/` and `mjcf/` of git revision `rev` of the checkout this package runs from."""
    root = Path(__file__).resolve().parents[3]
    try:
        tar = subprocess.run(
            ["git", "archive", "--format=tar", rev, "rcm_jax", "mjcf"],
            cwd=root,
            capture_output=True,
            check=True,
            timeout=60,
        ).stdout
    except (OSError, subprocess.SubprocessError) as err:
        detail = getattr(err, "stderr", b"") or b""
        raise ValueError(
            f"--baseline-rev {rev}: not a revision of a git checkout at {root.name}/ "
            f"({detail.decode(errors='replace').strip() or err})"
        ) from err
    with tempfile.TemporaryFile() as fh:
        fh.write(tar)
        fh.seek(0)
        with tarfile.open(fileobj=fh) as archive:
            archive.extractall(dest, filter="data")
    return dest


@contextlib.contextmanager
def baseline_source(baseline_rev: str | None = None, baseline_src: str | None = None):
    """(label, folder holding `rcm_jax/` and `mjcf/`) of the older tree that `--baseline-rev`
    (extracted into a temporary folder while the context lasts) or `--baseline-src` names, or
    None for neither."""
    if baseline_rev and baseline_src:
        raise ValueError("--baseline-rev and --baseline-src: give one of them")
    if baseline_src:
        src = Path(baseline_src)
        if not (src / "rcm_jax" / "__init__.py").is_file():
            raise ValueError(f"--baseline-src {baseline_src}: expected a folder holding rcm_jax/")
        yield f"source {src.name}", src.resolve()
    elif baseline_rev:
        with tempfile.TemporaryDirectory() as tmp:
            yield f"rev {baseline_rev}", _source_tree(baseline_rev, Path(tmp))
    else:
        yield None


def _measure(
    n: int,
    backends: list[str],
    pythonpath: str | None,
    expect: Path | None = None,
    fast: bool = False,
) -> dict:
    """Run the snippet in a fresh interpreter (with `pythonpath` first on the path); `expect`:
    the source tree whose `rcm_jax/` it must have imported."""
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = os.pathsep.join([pythonpath, env.get("PYTHONPATH", "")]).rstrip(
            os.pathsep
        )
    proc = subprocess.run(
        [sys.executable, "-c", _SNIPPET, str(n), ",".join(backends), "1" if fast else "0"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tempfile.gettempdir(),  # not the checkout: its rcm_jax/ must not shadow the tree's
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        raise RuntimeError(f"step cost: the measurement failed:\n{proc.stderr[-2000:]}")
    result = json.loads(lines[-1][len("RESULT ") :])
    want = None if expect is None else (Path(expect).resolve() / "rcm_jax")
    if want is not None and Path(result["tree"]).resolve() != want:
        raise RuntimeError(f"step cost: imported rcm_jax from {result['tree']}, not from {want}")
    return result


def step_cost(
    backends: list[str],
    n: int,
    baseline_rev: str | None = None,
    baseline_src: str | None = None,
    fast: bool = False,
) -> list[dict]:
    """Rows of XLA's flops and bytes accessed per member of one control step (vmapped over n
    thesis members), as traced, compiled alone and compiled in a scan body, for this checkout
    and, with `baseline_rev`, for that git revision (or the source tree `baseline_src`);
    `traced_sine_ops` counts the sine ops of the traced program (the DH chain's 14 per
    evaluation, its forward-mode tangent's 7, the force profile's, the angles'). `unlogged`:
    the step as the 9 of 10 steps of a rollout that logs every 10th run it (its row is dead
    code). With `fast`, for the `model` backend this checkout adds the fast path's step
    (`rcm_jax.loop.fast_step`, vmapped with the batch axis last)."""
    runs = []
    with baseline_source(baseline_rev, baseline_src) as base:
        if base is not None:
            label, tree = base
            runs.append((label, _measure(n, backends, str(tree), tree)))
    runs.append(("this checkout", _measure(n, backends, None, fast=fast)))
    rows = []
    for code, result in runs:
        for r in result["rows"]:
            rows.append(
                dict(
                    part="step cost",
                    code=f"{code} (rcm_jax {result['version']})",
                    backend=r["backend"],
                    batch=n,
                    traced_flops_per_member=r["traced"][0],
                    traced_bytes_per_member=r["traced"][1],
                    alone_flops_per_member=r["alone"][0],
                    alone_bytes_per_member=r["alone"][1],
                    in_scan_flops_per_member=r["in_scan"][0],
                    in_scan_bytes_per_member=r["in_scan"][1],
                    unlogged_flops_per_member=r.get("unlogged", (None, None))[0],
                    unlogged_bytes_per_member=r.get("unlogged", (None, None))[1],
                    traced_sine_ops=r["sines"],
                )
            )
    return rows

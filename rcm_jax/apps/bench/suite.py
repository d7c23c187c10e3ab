"""`rcm-jax bench`: throughputs measured side by side in one process on one host (the driver).

Every figure is the median of `repeats` timed calls after one untimed call (compile apart, and
reported as such), with its batch size, dtype and device. Parts:

  rollout   closed-loop thesis scenario (breathing force, observer) in env-steps/s, both backends
  grad      value-and-gradient of the tuning loss through the same rollout: env-steps/s, compile
            time and memory (XLA's buffer assignment for the program, and the device's peak)
  kernels   batched rnea / mass_matrix / Jacobians / control and observer step, against
            Pinocchio and MuJoCo C on all cores of this host (`rcm_jax.apps.bench.reference`)
  reference the same closed loop with MuJoCo C physics and NumPy control/observer, one process
            per core, checked against rcm_jax's trajectory before it is timed
  compile   time to the first result of the demo rollouts in fresh interpreters (with
            `--baseline-rev`, also the older revision's closed loop, in alternating rounds)
  profile   where the time of the rnea and CRBA kernels goes: JAX's profiler trace, each XLA
            thunk mapped to its HLO op and named scope (the "why" of the kernel rows)
  rollout-profile
            the same for one control step of the closed loop, each backend at its largest batch:
            wall and device time per step, kernels per step, XLA's bytes and flops of a step
            (the "why" of the rollout rows)
  grad-profile
            the same for the gradient part's program (largest --grad-sizes, first --remat), split
            also by pass: forward, checkpointed steps recomputed, backward (the "why" of the
            gradient's ratio to the forward)
  step-cost XLA's flops and bytes per member of one control step, as traced and as compiled,
            of this checkout and (`--baseline-rev`) of an older git revision, in one run
  mjx-impl  MJX's own step under impl="jax" and impl="warp" (`mjx_impl`): steps/s, agreement,
            whether the gradient runs

An env-step is one member advanced by one control period (1 ms), whatever the substeps. The rows
come from `rollouts`, `kernels`, `reference`, `profiling` and `compile_time`; the report and its
verdicts from `report`.
"""

from __future__ import annotations

from rcm_jax.apps.bench.compile_time import time_to_first_result
from rcm_jax.apps.bench.host import cpu_count
from rcm_jax.apps.bench.kernels import KERNELS, kernel_throughput
from rcm_jax.apps.bench.mjx_impl import mjx_impl_rows
from rcm_jax.apps.bench.profiling import grad_profile, kernel_profile, rollout_profile
from rcm_jax.apps.bench.reference.kernels import kernel_references
from rcm_jax.apps.bench.reference.run import reference_throughput
from rcm_jax.apps.bench.report import device_line, format_table, targets
from rcm_jax.apps.bench.rollouts import REMATS, gradient_throughput, rollout_throughput
from rcm_jax.apps.bench.step_cost import baseline_source, step_cost
from rcm_jax.loop.fast_step import FAST_MIN_BATCH

PARTS = (
    "rollout",
    "grad",
    "memory",
    "kernels",
    "reference",
    "compile",
    "profile",
    "rollout-profile",
    "grad-profile",
    "step-cost",
    "mjx-impl",
)


def _ints(text: str, name: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{name}: expected comma-separated integers, got {text!r}") from None
    if not vals or min(vals) < 1:
        raise ValueError(f"{name}: expected positive integers, got {text!r}")
    return vals


def _names(text: str, name: str, allowed) -> list[str]:
    """The names of a comma-separated flag, each one of `allowed` (ValueError naming the flag)."""
    names = [s for s in text.split(",") if s]
    for s in names:
        if s not in allowed:
            raise ValueError(f"{name}: unknown {s!r}; expected from {list(allowed)}")
    return names


STEPS = ("reference", "fast")  # the reference step and the fast path (`rcm_jax.loop.fast_step`)


def run_bench(args, log=print, partial=None) -> list[str]:
    """Run the requested parts; returns the report's lines (also printed as rows arrive).

    `partial(lines)` receives the report so far after every row, so a run cut short (a time
    limit, an interruption) still leaves the rows it measured."""
    parts = [p for p in args.parts.split(",") if p]
    for p in parts:
        if p not in PARTS:
            raise ValueError(f"--parts: unknown {p!r}; expected from {list(PARTS)}")
    backends = [b for b in args.backends.split(",") if b]
    for b in backends:
        if b not in ("model", "mjx"):
            raise ValueError(f"--backends: unknown {b!r}; expected model, mjx")
    baseline = {k: getattr(args, k, None) for k in ("baseline_rev", "baseline_src")}
    if "step-cost" in parts or "compile" in parts:
        with baseline_source(**baseline):  # a bad revision or folder, before any measurement
            pass
    first_result_repeats = getattr(args, "first_result_repeats", 1)
    if first_result_repeats < 1:
        raise ValueError(f"--first-result-repeats: expected at least 1, got {first_result_repeats}")
    lines = [
        f"Device: {device_line()}; float32 unless marked.",
        "",
    ]
    sections: dict[str, list[dict]] = {}

    def report():
        out = list(lines)
        for name, rows in sections.items():
            out += [f"## {name}", "", *format_table(rows), ""]
        return out + ["## Ratios and targets", "", *targets(sections), ""]

    def add(section, row):
        sections.setdefault(section, []).append(row)
        log(f"{section}: " + ", ".join(f"{k}={v}" for k, v in row.items()))
        if partial is not None:
            partial(report() + ["(incomplete: the run is still going or was cut short)", ""])

    rollout_steps = _names(args.rollout_steps, "--rollout-steps", STEPS)
    grad_steps = _names(args.grad_steps, "--grad-steps", STEPS)
    if "rollout" in parts:
        for b in backends:
            for n in _ints(args.sizes if b == "model" else args.mjx_sizes, "--sizes"):
                if b != "model" or n < FAST_MIN_BATCH:  # one path: the reference step
                    add("rollout", rollout_throughput(b, n, args.duration, args.repeats))
                    continue
                for step in rollout_steps:  # the fast and the reference step side by side
                    fast = step == "fast"
                    add("rollout", rollout_throughput(b, n, args.duration, args.repeats, fast))
    grad_backends = [b for b in (args.grad_backends or args.backends).split(",") if b]
    remats = _names(args.remat, "--remat", REMATS)
    if "grad" in parts:
        for b in grad_backends:
            for n in _ints(args.grad_sizes, "--grad-sizes"):
                for remat in remats:
                    if "reference" in grad_steps:
                        add(
                            "grad",
                            gradient_throughput(
                                b, n, args.grad_duration, max(1, args.repeats - 1), remat
                            ),
                        )
                    if "fast" in grad_steps and b == "model" and n >= FAST_MIN_BATCH:
                        add(
                            "grad",
                            gradient_throughput(
                                b, n, args.grad_duration, max(1, args.repeats - 1), remat, fast=True
                            ),
                        )
    if "memory" in parts:
        for b in grad_backends:
            for remat in remats:
                add(
                    "memory",
                    gradient_throughput(
                        b, args.mem_batch, args.mem_duration, remat=remat, run=False
                    ),
                )
    if "kernels" in parts:
        threads = cpu_count()
        for n in _ints(args.kernel_sizes, "--kernel-sizes"):
            for k in KERNELS:
                for x64 in (True, False):
                    add("kernels", kernel_throughput(k, n, x64, args.repeats))
            for row in kernel_references(n, threads, args.repeats):
                add("kernels", row)
    if "reference" in parts:
        for n in _ints(args.ref_sizes, "--ref-sizes"):
            add(
                "reference",
                reference_throughput(
                    n, args.duration, cpu_count(), repeats=max(1, args.repeats - 1), check=True
                ),
            )
    if "profile" in parts:
        for n in _ints(args.kernel_sizes, "--kernel-sizes"):
            for k in ("rnea", "crba"):
                for row in kernel_profile(k, n, x64=True, repeats=args.repeats):
                    add("profile", row)
    if "rollout-profile" in parts:
        for b in backends:
            n = max(_ints(args.sizes if b == "model" else args.mjx_sizes, "--sizes"))
            for row in rollout_profile(b, n, args.profile_steps):
                add("rollout profile", row)
    if "grad-profile" in parts:
        for b in grad_backends:
            n = max(_ints(args.grad_sizes, "--grad-sizes"))
            for row in grad_profile(b, n, args.grad_duration, remats[0]):
                add("grad profile", row)
    if "step-cost" in parts:
        n = max(_ints(args.sizes, "--sizes"))
        for row in step_cost(backends, n, **baseline, fast=True):
            add("step cost", row)
    if "mjx-impl" in parts:
        for n in _ints(args.impl_sizes, "--impl-sizes"):
            for row in mjx_impl_rows(n, args.impl_steps, args.repeats):
                add("mjx impl", row)
    if "compile" in parts:
        with baseline_source(**baseline) as base:
            for row in time_to_first_result(first_result_repeats, base):
                add("compile", row)
    return report()

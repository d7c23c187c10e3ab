"""Command line: `rcm-jax demo | reproduce | simulate | kinematic | tune | sweep | plot | bench |
mjcf | consistent`."""

from __future__ import annotations

import argparse
import sys

from rcm_jax.apps import runtime

# the context every command runs in; its home is `rcm_jax.apps.runtime` (kept here for callers)
matmul_precision = runtime.matmul_precision


def _cmd_demo(args) -> int:
    from rcm_jax.apps.experiments import run_kinematic
    from rcm_jax.apps.reproduce import run_reproduce

    run_kinematic(args.out + "/kinematic")
    run_reproduce(args.out + "/thesis", backend=args.backend)
    return 0


def _cmd_reproduce(args) -> int:
    from rcm_jax.apps.reproduce import run_reproduce
    from rcm_jax.loop.scenario import load_fragment

    gains = load_fragment(args.gains) if args.gains else None
    run_reproduce(args.out, backend=args.backend, quick=args.quick, gains=gains)
    return 0


def _cmd_kinematic(args) -> int:
    from rcm_jax.apps.experiments import run_kinematic

    run_kinematic(args.out, K_range=args.k_range)
    return 0


def _cmd_simulate(args) -> int:
    import json
    from pathlib import Path

    import jax
    import numpy as np

    from rcm_jax.apps.progress import TextBar
    from rcm_jax.core.params import lwr4plus
    from rcm_jax.loop import progress
    from rcm_jax.loop.metrics import trajectory_metrics
    from rcm_jax.loop.scenario import load_scenario
    from rcm_jax.loop.sim import simulate

    sc = load_scenario(args.scenario)
    if args.backend:
        sc = sc.replace(backend=args.backend)
    progress.set_reporter(TextBar(Path(args.scenario).stem))
    traj = jax.tree_util.tree_map(np.asarray, simulate(sc, progress=True))
    progress.set_reporter(None)
    p = lwr4plus()
    m = trajectory_metrics(traj, sc, p.q_min, p.q_max)
    metrics = {k: np.asarray(v).tolist() for k, v in m._asdict().items()}
    out = Path(args.out or Path("results") / "simulate" / Path(args.scenario).stem)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "trajectory.npz", **traj._asdict())
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    for k, v in metrics.items():
        print(f"{k:28s} {v}")
    print(f"wrote {out}/trajectory.npz and metrics.json")
    return 0


def _cmd_sweep(args) -> int:
    from rcm_jax.apps.sweep import load_sweep, run_sweep

    sweep = load_sweep(args.file, gains=args.gains)
    result = run_sweep(sweep, out=args.out, chunk=args.chunk, max_chunks=args.max_chunks)
    if not result["complete"]:
        return 1
    if not args.no_plot:
        from rcm_jax.apps.plots.sweep import plot_store

        plot_store(result["out"])
    return 0


def _cmd_plot(args) -> int:
    from rcm_jax.apps.plots.sweep import plot_store

    plot_store(args.dir)
    return 0


def _cmd_bench(args) -> int:
    import shlex

    from rcm_jax.apps.bench.suite import run_bench
    from rcm_jax.apps.files import atomic_write

    command = "rcm-jax bench " + " ".join(shlex.quote(a) for a in args.argv)

    def write(lines):
        text = "\n".join(["# rcm-jax bench", "", f"Command: `{command}`", "", *lines]) + "\n"
        if args.out:  # rewritten after each part: an interrupted run leaves the parts so far
            atomic_write(args.out, text)
        return text

    print(write(run_bench(args, partial=write)))
    if args.out:
        print(f"wrote {args.out}")
    return 0


def _cmd_tune(args) -> int:
    import time
    from pathlib import Path

    from rcm_jax.apps.tuning import load_tune_config, random_search, run_tuning, write_report

    cfg = load_tune_config(args.file)
    out = Path(args.out)
    result = run_tuning(cfg, checkpoint=out / "checkpoint.pkl")
    if not result["finished"]:
        print("tune: stopped before the end; run again to resume")
        return 1
    t0 = time.perf_counter()
    best, _ = random_search(cfg, result["steps_done"], result["train"], result["loss"], cfg.seed)
    write_report(cfg, result, out, time.perf_counter() - t0, best)
    return 0


def _cmd_mjcf(args) -> int:
    from rcm_jax.apps.files import atomic_write
    from rcm_jax.loop.mjcf import consistent_mjcf_xml

    text, report = consistent_mjcf_xml(trocar_world=tuple(args.trocar))
    path = atomic_write(args.out, text)
    print(f"wrote {path}: {report.describe()}")
    return 0


def _cmd_consistent(args) -> int:
    import jax
    import numpy as np

    from rcm_jax.core.identification import physically_consistent
    from rcm_jax.core.params import inertia_consistency, load_params

    with jax.enable_x64(True):
        table = load_params()
        print("table parameters:")
        for r in inertia_consistency(table):
            print("  " + r.describe())
        fitted, report = physically_consistent(table, return_report=True)
        print("physically consistent equivalent:")
        for r in inertia_consistency(fitted):
            print(f"  {r.describe()}, eigenvalues {np.round(r.eigenvalues, 6)}")
        print(report.describe())
    return 0


def main(argv=None) -> int:
    """Parse `argv` (default `sys.argv[1:]`) and run the command; returns the exit status.

    Before the command, the process gets XLA's CPU flags and matplotlib's headless backend
    (`rcm_jax.apps.runtime`); the command runs at full float32 matmul precision."""
    parser = argparse.ArgumentParser(prog="rcm-jax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="the main job: kinematic RCM experiment on the CPU")
    p.add_argument("--out", default="results", help="results directory (default: results)")
    p.add_argument("--backend", choices=("model", "mjx"), default="model")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("reproduce", help="thesis chapters 5-6 in closed loop -> results/thesis")
    p.add_argument("--out", default="results/thesis")
    p.add_argument(
        "--backend",
        choices=("model", "mjx"),
        default="model",
        help="physics: rcm_jax's own dynamics (CPU default) or MuJoCo MJX",
    )
    p.add_argument("--quick", action="store_true", help="10x shorter runs (smoke test)")
    p.add_argument(
        "--gains",
        default=None,
        help="scenario fragment replacing the thesis gains (tuned_gains.toml)",
    )
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("kinematic", help="thesis section 5.2 kinematic RCM experiment")
    p.add_argument("--out", default="results/kinematic")
    p.add_argument("--k-range", type=float, default=5.0, help="joint-range null-space gain")
    p.set_defaults(func=_cmd_kinematic)

    p = sub.add_parser("simulate", help="run one scenario TOML in closed loop")
    p.add_argument("scenario", help="scenario file, e.g. sweeps/scenarios/breathing_contact.toml")
    p.add_argument("--out", default=None, help="output directory (default results/simulate/NAME)")
    p.add_argument("--backend", choices=("model", "mjx"), default=None)
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("tune", help="tune gains by gradients through closed-loop rollouts")
    p.add_argument("file", help="tuning file, e.g. sweeps/tune_default.toml")
    p.add_argument("--out", default="results/tuning")
    p.set_defaults(func=_cmd_tune)

    p = sub.add_parser("sweep", help="run (or resume) a parameter sweep file into a result store")
    p.add_argument("file", help="sweep file, e.g. sweeps/observer_bandwidth.toml")
    p.add_argument("--out", default=None, help="result directory (default results/<name>)")
    p.add_argument("--chunk", type=int, default=None, help="members per compiled call")
    p.add_argument("--max-chunks", type=int, default=None, help="stop after this many chunks")
    p.add_argument("--no-plot", action="store_true", help="skip the figures at the end")
    p.add_argument(
        "--gains", default=None, help="scenario fragment merged into the base (tuned_gains.toml)"
    )
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser("plot", help="redraw a sweep's figures from its result store")
    p.add_argument("dir", help="result directory of a sweep, e.g. results/observer_bandwidth")
    p.set_defaults(func=_cmd_plot)

    p = sub.add_parser("bench", help="throughputs side by side (see rcm_jax.apps.bench.suite)")
    p.add_argument(
        "--parts",
        default="rollout,grad,memory,kernels,profile,rollout-profile,step-cost,reference,compile",
    )
    p.add_argument("--backends", default="model,mjx")
    p.add_argument("--sizes", default="1,64,1024", help="batch sizes of the model backend")
    p.add_argument("--mjx-sizes", default="1,64,1024", help="batch sizes of the mjx backend")
    p.add_argument("--duration", type=float, default=1.0, help="simulated s per rollout")
    p.add_argument("--grad-backends", default=None, help="backends of grad/memory (--backends)")
    p.add_argument("--grad-sizes", default="64", help="batch sizes of the gradient part")
    p.add_argument("--grad-duration", type=float, default=1.0, help="simulated s per gradient")
    p.add_argument("--remat", default="step", help="checkpointing of the gradient: step,sample")
    p.add_argument("--mem-batch", type=int, default=1024, help="batch of the memory part")
    p.add_argument("--mem-duration", type=float, default=10.0, help="s of the memory part")
    p.add_argument("--kernel-sizes", default="1024", help="batch sizes of the kernel part")
    p.add_argument("--ref-sizes", default="64", help="members of the CPU reference loop")
    p.add_argument(
        "--profile-steps", type=int, default=100, help="control steps of the rollout profile"
    )
    p.add_argument(
        "--baseline-rev",
        default=None,
        help="step-cost: also measure this git revision of the checkout (e.g. a tag)",
    )
    p.add_argument(
        "--baseline-src",
        default=None,
        help="step-cost: also measure the rcm_jax/ in this folder (an older source tree)",
    )
    p.add_argument("--repeats", type=int, default=3, help="timed calls per figure (median)")
    p.add_argument("--out", default=None, help="write the report here (markdown)")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("mjcf", help="fit consistent inertias and write the MJCF model")
    p.add_argument("--out", default="mjcf/lwr4plus.xml")
    p.add_argument("--trocar", type=float, nargs=3, default=(0.5, 0.5, 0.0), metavar="X")
    p.set_defaults(func=_cmd_mjcf)

    p = sub.add_parser("consistent", help="report inertia consistency and the equivalent set")
    p.set_defaults(func=_cmd_consistent)

    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)[1:]
    runtime.configure_xla_cpu()  # before the command's first JAX computation starts XLA
    runtime.use_headless_matplotlib()
    try:
        with runtime.matmul_precision():
            return args.func(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"rcm-jax {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

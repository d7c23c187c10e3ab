"""One batched call over thousands of closed-loop scenarios, on both physics backends.

Each member is the thesis scenario at the converged RCM pose with its own breathing force
(frequency 0.1-2 Hz, amplitude 0.5-3 N, direction in the horizontal plane) and its own observer
gain K_0 (2-100 /s). The script checks that the `model` and `mjx` backends agree on the same
members, and reports wall time and env-steps per second (members x control steps / second, compile
excluded, second call timed). Writes a markdown report.

    python sweeps/batch_scale.py --sizes 256,4096 --duration 1.0 --out results/batch_scale.md
"""

from __future__ import annotations

import argparse
import platform
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import rcm_jax
from rcm_jax.apps.bench import thesis_members, timed
from rcm_jax.loop import sim
from rcm_jax.loop.metrics import batch_metrics, summarize


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="256,4096")
    ap.add_argument("--duration", type=float, default=1.0, help="s of simulated time per member")
    ap.add_argument("--backends", default="model,mjx")
    ap.add_argument("--check", type=int, default=64, help="members compared across backends")
    ap.add_argument("--out", default="results/batch_scale.md")
    args = ap.parse_args(argv)
    rcm_jax.configure_xla_cpu()  # before the first JAX computation: XLA reads its flags once
    p = rcm_jax.lwr4plus()
    sizes = [int(s) for s in args.sizes.split(",")]
    backends = args.backends.split(",")
    lines = [
        "# Batched closed loop: thousands of scenarios in one call",
        "",
        f"Command: `python sweeps/batch_scale.py --sizes {args.sizes} --duration "
        f"{args.duration} --backends {args.backends}`",
        f"Device: {jax.devices()[0].device_kind} ({jax.default_backend()}), host "
        f"{platform.machine()}, JAX {jax.__version__}, float32.",
        "",
        "| backend | members | control steps | compile+run s | run s | env-steps/s | "
        "diverged | mean est. RMS rel |",
        "|---|---|---|---|---|---|---|---|",
    ]
    trajs = {}
    for backend in backends:
        for n in sizes:
            batch = thesis_members(n, args.duration, backend)
            first, run, traj = timed(sim.simulate_batch, batch, repeats=1)  # compile, then run
            m = batch_metrics(traj, batch, p.q_min, p.q_max)
            steps = batch.n_steps
            rate = n * steps / run
            lines.append(
                f"| {backend} | {n} | {steps} | {first:.1f} | {run:.2f} | {rate:.3g} | "
                f"{int(np.sum(m.diverged))} | "
                f"{float(summarize(m.estimation_rms_rel, m.diverged)):.4f} |"
            )
            print(lines[-1], flush=True)
            trajs[(backend, n)] = traj
    if "model" in backends and "mjx" in backends:
        n = sizes[0]
        k = min(args.check, n)
        a, b = trajs[("model", n)], trajs[("mjx", n)]
        dq = float(jnp.max(jnp.abs(a.q[:k] - b.q[:k])))
        df = float(jnp.max(jnp.abs(a.f_hat[:k] - b.f_hat[:k])))
        lines += [
            "",
            f"Backends agree on the first {k} members of the {n}-member batch: "
            f"max |q_model - q_mjx| = {dq:.2e} rad, max |f_hat difference| = {df:.2e} N.",
        ]
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()

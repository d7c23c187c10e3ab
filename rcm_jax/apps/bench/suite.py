"""`rcm-jax bench`: throughputs measured side by side in one process on one host.

Every figure is the median of `repeats` timed calls after one untimed call (compile apart, and
reported as such), with its batch size, dtype and device. Parts:

  rollout   closed-loop thesis scenario (breathing force, observer) in env-steps/s, both backends
  grad      value-and-gradient of the tuning loss through the same rollout: env-steps/s, compile
            time and memory (XLA's buffer assignment for the program, and the device's peak)
  kernels   batched rnea / mass_matrix / Jacobians / control and observer step, against
            Pinocchio and MuJoCo C on all cores of this host (`rcm_jax.apps.bench.reference`)
  reference the same closed loop with MuJoCo C physics and NumPy control/observer, one process
            per core, checked against rcm_jax's trajectory before it is timed
  compile   time to the first result of the demo rollout
  profile   where the time of the rnea and CRBA kernels goes: JAX's profiler trace, each XLA
            thunk mapped to its HLO op and named scope (the "why" of the kernel rows)
  rollout-profile
            the same for one control step of the closed loop, each backend at its largest batch:
            wall and device time per step, kernels per step, XLA's bytes and flops of a step
            (the "why" of the rollout rows)

An env-step is one member advanced by one control period (1 ms), whatever the substeps.
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import gzip
import json
import platform
import re
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from rcm_jax.apps.bench.reference import cpu_count, random_states

Q_CONV = [-1.7549582, -2.0145941, 1.395171, -1.1897038, -0.80003202, -1.1183525, 0.0]


def thesis_members(n: int, duration: float, backend: str, seed: int = 0, log_every: int = 10):
    """n members of the thesis scenario at the converged RCM pose, each with its own breathing-
    rate sine force (0.1-2 Hz, 0.5-3 N, horizontal direction) and observer gain K_0 (2-100 /s)."""
    from rcm_jax.loop import sim
    from rcm_jax.loop.scenario import make_scenario

    sc = make_scenario(
        {
            "task": {"q0": Q_CONV},
            "force": {"kind": "sine", "amplitude": 1.0, "frequency": 0.25, "t_on": 0.1},
            "timing": {"duration": duration, "log_every": log_every, "settle_time": 0.1},
            "sim": {"backend": backend},
        }
    )
    rng = np.random.default_rng(seed)
    hz = rng.uniform(0.1, 2.0, n)
    amp = rng.uniform(0.5, 3.0, n)
    ang = rng.uniform(0, 2 * np.pi, n)
    u = np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], 1)
    k0 = np.exp(rng.uniform(np.log(2.0), np.log(100.0), n))
    batch = sim.tile(sc, n)
    force = dataclasses.replace(
        batch.force,
        sine_amp=jnp.asarray(amp[:, None] * u, batch.force.sine_amp.dtype),
        sine_hz=jnp.asarray(hz, batch.force.sine_hz.dtype),
    )
    return batch.replace(
        force=force, K_0=jnp.asarray(np.repeat(k0[:, None], 7, 1), batch.K_0.dtype)
    )


def timed(fn, *args, repeats: int = 3):
    """(first call s, median of `repeats` further calls s, last result)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times), out


def device_line() -> str:
    d = jax.devices()[0]
    return (
        f"{len(jax.devices())} x {d.device_kind} ({jax.default_backend()}), host "
        f"{platform.machine()} with {cpu_count()} CPU cores, JAX {jax.__version__}"
    )


def _peak_bytes() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def _program_bytes(compiled) -> int | None:
    """Bytes XLA assigned to the program: arguments + outputs + temporaries (no aliasing)."""
    try:
        ma = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None
    if ma is None:
        return None
    return int(
        ma.argument_size_in_bytes
        + ma.output_size_in_bytes
        + ma.temp_size_in_bytes
        - ma.alias_size_in_bytes
    )


def rollout_throughput(backend: str, n: int, duration: float, repeats: int = 3) -> dict:
    from rcm_jax.loop import sim

    batch = thesis_members(n, duration, backend)
    first, run, traj = timed(sim.simulate_batch, batch, repeats=repeats)
    steps = batch.n_steps
    return dict(
        part="rollout",
        backend=backend,
        batch=n,
        steps=steps,
        dtype=str(batch.K_0.dtype),
        compile_s=first - run,
        run_s=run,
        env_steps_per_s=n * steps / run,
        diverged=int(np.sum(np.asarray(traj.diverged[:, -1]))),
    )


def gradient_throughput(
    backend: str,
    n: int,
    duration: float,
    repeats: int = 2,
    remat: str = "step",
    run: bool = True,
) -> dict:
    """value_and_grad of the default tuning loss over n thesis members (K_rcm, K_t, K_0).

    With run=False the program is only compiled: its memory is XLA's buffer assignment
    (arguments + outputs + temporaries), exact for this backend without running it."""
    from rcm_jax.apps.tuning import loss as tune
    from rcm_jax.core.params import lwr4plus

    batch = thesis_members(n, duration, backend)
    loss = tune.make_loss(lwr4plus(), tune.LossWeights(), batch, remat=remat)
    theta = tune.init(jax.tree_util.tree_map(lambda x: x[0], batch), ("K_rcm", "K_t", "K_0"))
    t0 = time.perf_counter()
    compiled = jax.jit(jax.value_and_grad(loss, has_aux=True)).lower(theta, batch).compile()
    compile_s = time.perf_counter() - t0
    program = _program_bytes(compiled)
    row = dict(
        part="grad" if run else "memory",
        backend=backend,
        batch=n,
        steps=batch.n_steps,
        dtype=str(batch.K_0.dtype),
        remat=remat,
        compile_s=compile_s,
    )
    program_GB = None if program is None else program / 1e9
    if not run:
        return dict(row, program_GB=program_GB)
    _, run_s, ((value, _), grad) = timed(compiled, theta, batch, repeats=repeats)
    finite = bool(np.isfinite(float(value))) and all(
        bool(np.all(np.isfinite(np.asarray(g)))) for g in grad.values()
    )
    return dict(
        row,
        run_s=run_s,
        env_steps_per_s=n * batch.n_steps / run_s,
        program_GB=program_GB,
        device_peak_GB=None if _peak_bytes() is None else _peak_bytes() / 1e9,
        finite=finite,
    )


# name of the function in `_kernel_fns`: (kernel, what rcm_jax computes)
KERNELS = {
    "rnea": ("rnea", "RNEA"),
    "crba": ("mass_matrix", "CRBA"),
    "mass_matrix_ne": ("mass_matrix", "7 Newton-Euler columns"),
    "jacobians": ("jacobian", "P6/P7 Jacobians"),
    "control_step": ("control_step", "RCM law eq. 3.10"),
    "observer_step": ("observer_step", "observer + force estimate"),
}


def _kernel_fns(params):
    """{name: f(q, qd, qdd) for one arm}: the batched kernels of the comparison."""
    from rcm_jax.core import dynamics, kinematics, observer, rcm
    from rcm_jax.loop.scenario import make_scenario

    sc = make_scenario({"task": {"q0": Q_CONV}}, dtype=params.mass.dtype)
    target = rcm.RCMTarget(
        kinematics.world_to_base(params, sc.trocar_world), sc.lambda0, sc.gamma_d, sc.psi_d_world
    )
    K0 = sc.K_0

    def control_step(q, qd, qdd):
        xdot, _ = rcm.rcm_control(params, sc.gains, q, sc.lambda0, target, sc.options)
        return xdot

    def observer_step(q, qd, qdd):
        st = observer.ObserverState(jnp.zeros_like(q), jnp.zeros_like(q))
        new = observer.observer_update(params, K0, st, q, qd, qdd, 1e-3)
        _, _, J6, J7 = kinematics.p6_p7_jacobians(params, q)
        return observer.force_from_residual(J6 + sc.lambda0 * (J7 - J6), new.r)

    return {
        "rnea": lambda q, qd, qdd: dynamics.rnea(params, q, qd, qdd),
        "crba": lambda q, qd, qdd: dynamics.crba(params, q),
        "mass_matrix_ne": lambda q, qd, qdd: dynamics.mass_matrix_ne(params, q),
        "jacobians": lambda q, qd, qdd: kinematics.p6_p7_jacobians(params, q)[2:],
        "control_step": control_step,
        "observer_step": observer_step,
    }


def _kernel_program(kernel: str, n: int, x64: bool):
    """`kernel` jitted and vmapped over n states, the states (bench_ref.random_states) and the
    dtype. Call inside `jax.enable_x64(x64)`, so the parameters take that context's dtype."""
    from rcm_jax.core.params import lwr4plus

    dtype = jnp.float64 if x64 else jnp.float32
    fn = jax.jit(jax.vmap(_kernel_fns(lwr4plus())[kernel]))
    return fn, tuple(jnp.asarray(x, dtype) for x in random_states(n)), dtype


def kernel_throughput(kernel: str, n: int, x64: bool = True, repeats: int = 5) -> dict:
    """rcm_jax's `kernel` vmapped over n states, jitted; calls (arm evaluations) per second."""
    with jax.enable_x64(x64):
        fn, (q, qd, qdd), dtype = _kernel_program(kernel, n, x64)
        first, run, _ = timed(fn, q, qd, qdd, repeats=repeats)
        flops = _cost(fn.lower(q, qd, qdd), "flops")
    name, what = KERNELS[kernel]
    return dict(
        part="kernels",
        kernel=name,
        impl=f"rcm_jax {what} (jit+vmap)",
        batch=n,
        dtype=str(jnp.dtype(dtype)),
        threads="XLA",
        compile_s=first - run,
        run_s=run,
        calls_per_s=n / run,
        flops_per_call=None if flops is None else flops / n,
        GFLOP_per_s=None if flops is None else flops / run / 1e9,
    )


_HLO_LINE = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = .*? ([a-z][\w\-]*)\(")


def _hlo_ops(hlo_text: str) -> dict[str, tuple[str, str]]:
    """{instruction name: (opcode, op_name metadata)} of a compiled module's text."""
    ops = {}
    for line in hlo_text.splitlines():
        m = _HLO_LINE.match(line)
        if m:
            name, opcode = m.group(1), m.group(2)
            meta = re.search(r'op_name="([^"]*)"', line)
            ops[name] = (opcode, meta.group(1) if meta else "")
    return ops


def _op_class(name: str, opcode: str) -> str:
    """A thunk's kind of work, from its HLO opcode and (for fusions) the name XLA gave it."""
    if opcode == "dot" or name.startswith("dot"):
        return "dot_general"
    if "concatenate" in name:
        return "concatenate (stack)"
    if opcode in ("copy", "transpose") or "copy" in name or "transpose" in name:
        return "copy/transpose"
    if "reduce" in name:
        return "reduce"
    if opcode == "fusion":
        return "elementwise fusion"
    return opcode


def _scope(op_name: str) -> str:
    """The named scopes of an op: 'jit(f)/vmap(rnea)/forward_kinematics/stack' -> 'rnea/
    forward_kinematics'."""
    parts = op_name.split("/")[1:-1]
    parts = [re.sub(r"^(vmap|jvp|transpose)\((.*)\)$", r"\2", x) for x in parts]
    # loop and remat wrappers; eval_jaxpr is the GPU's name for the scan body's inner jaxprs
    loop = ("while", "body", "cond", "closed_call", "checkpoint", "remat", "rematted_computation")
    loop += ("eval_jaxpr",)
    return "/".join(x for x in parts if x and x not in loop) or "-"


def _trace(compiled, args, repeats: int, warm: bool = False) -> tuple[list[dict], dict]:
    """JAX's profiler trace of `repeats` calls of `compiled(*args)` (after one untimed call,
    unless `warm`: it has run already): (complete events, {pid: process name})."""
    if not warm:
        jax.block_until_ready(compiled(*args))
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp, create_perfetto_trace=True)
        try:
            for _ in range(repeats):
                jax.block_until_ready(compiled(*args))
        finally:
            jax.profiler.stop_trace()
        traces = glob.glob(f"{tmp}/**/perfetto_trace.json.gz", recursive=True)
        if not traces:
            raise RuntimeError("bench profile: the profiler wrote no perfetto trace")
        with gzip.open(traces[0]) as fh:
            trace = json.load(fh)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {"process_name": {}, "thread_name": {}}
    for e in events:
        if e.get("ph") == "M" and e.get("name") in names:
            key = e.get("pid") if e["name"] == "process_name" else (e.get("pid"), e.get("tid"))
            names[e["name"]][key] = str((e.get("args") or {}).get("name", ""))
    pids = names["process_name"]
    keep = _device_threads(pids, names["thread_name"])
    complete = [e for e in events if e.get("ph") == "X"]
    if keep is not None:
        complete = [e for e in complete if (e.get("pid"), e.get("tid")) in keep]
    return complete, pids


# Lines a GPU trace derives from the stream events (one event per module, op, step or scope):
# summing them with the streams would count the same time twice.
_DERIVED_LINES = ("XLA Modules", "XLA Ops", "Steps", "TensorFlow", "Framework", "Source", "Launch")


def _device_threads(pids: dict, threads: dict) -> set | None:
    """(pid, tid) of the GPU's stream lines (kernels, copies) in a trace, or None on a trace
    with no GPU process (the CPU: keep everything, `_device_events` picks the thunks). Lines
    named "Stream ..." where there are any, else every line of a GPU process but the derived ones
    (None too where the GPU's lines are not named)."""
    gpu = {pid for pid, name in pids.items() if "GPU" in name}
    if not gpu:
        return None
    lines = {key: name for key, name in threads.items() if key[0] in gpu}
    if not lines:  # no line named: keep every event (`_device_events` keeps the GPU's)
        return None
    streams = {key for key, name in lines.items() if name.startswith("Stream")}
    if streams:
        return streams
    return {key for key, name in lines.items() if not name.startswith(_DERIVED_LINES)}


def _device_events(events, pids, ops) -> list[tuple[str, float]]:
    """(HLO instruction or event name, duration us) of the work the device did: on a GPU every
    event on a GPU stream (kernels, copies; a kernel is named by its HLO op, or by the fusion
    whose name it carries), on the CPU the thunks of the program's HLO instructions."""
    gpu = jax.default_backend() == "gpu"
    out = []
    for e in events:
        args = e.get("args") or {}
        name = args.get("hlo_op") or e.get("name", "")
        if gpu:
            if "GPU" not in pids.get(e.get("pid"), ""):
                continue
        elif name not in ops:
            continue
        out.append((name, float(e.get("dur", 0.0))))
    return out


def _by_scope(device_events, ops):
    """{(named scope, kind of op): (summed us, events)} of `_device_events`."""
    total = collections.Counter()
    count = collections.Counter()
    for name, us in device_events:
        if name in ops:
            opcode, op_name = ops[name]
            key = (_scope(op_name), _op_class(name, opcode))
        elif name.startswith("command_buffer"):  # kernels XLA launched as one CUDA graph
            key = ("-", "CUDA graph (command buffer)")
        else:  # a copy or an event XLA did not name after an instruction
            key = ("-", re.sub(r"[\s_]*\d+$", "", name)[:40] or "?")
        total[key] += us
        count[key] += 1
    return total, count


def _top(total, count, top):
    ranked = total.most_common()
    if len(ranked) > top:
        rest = ranked[top:]
        ranked = ranked[:top] + [(("(rest)", "-"), sum(us for _, us in rest))]
        count[("(rest)", "-")] = sum(count[key] for key, _ in rest)
    return ranked


def kernel_profile(kernel: str, n: int, x64: bool = True, repeats: int = 3, top: int = 8):
    """Where XLA spends `kernel`'s time (vmapped over n states, jitted): JAX's profiler trace of
    `repeats` calls; every thunk is mapped to its HLO instruction, and the time is summed by
    (named scope, kind of op). Thunks of one call can overlap on several threads, so shares are
    of the summed thunk time, not of wall time. Rows: the `top` largest, then the rest."""
    with jax.enable_x64(x64):
        fn, states, dtype = _kernel_program(kernel, n, x64)
        compiled = fn.lower(*states).compile()
        ops = _hlo_ops(compiled.as_text())
        events, pids = _trace(compiled, states, repeats)
    total, count = _by_scope(_device_events(events, pids, ops), ops)
    if not total:
        raise RuntimeError(f"kernel_profile: no thunk of {kernel}'s program in the trace")
    all_us = sum(total.values())
    name, what = KERNELS[kernel]
    rows = []
    for (scope, kind), us in _top(total, count, top):
        rows.append(
            dict(
                part="profile",
                kernel=name,
                impl=f"rcm_jax {what} (jit+vmap)",
                batch=n,
                dtype=str(jnp.dtype(dtype)),
                scope=scope,
                op=kind,
                thunks=count[(scope, kind)] // repeats,
                us_per_batch=us / repeats,
                share=us / all_us,
            )
        )
    return rows


def _step_cost(backend: str, n: int) -> tuple[float | None, float | None]:
    """XLA's (flops, bytes accessed) per member of one control step compiled on its own, vmapped
    over n members (a rollout's loop body; XLA's cost analysis does not count loop trips)."""
    from rcm_jax.loop import sim

    batch = thesis_members(n, 0.01, backend)
    inputs = sim.inputs_for(batch)

    def init(sc):
        return sim.init_state(sim.models_for(*inputs, sc), sc)

    def step(sc, s):
        return sim.control_step(sim.models_for(*inputs, sc), sc, s)

    compiled = jax.jit(jax.vmap(step)).lower(batch, jax.jit(jax.vmap(init))(batch)).compile()
    flops, nbytes = _cost(compiled, "flops"), _cost(compiled, "bytes accessed")
    return (None if flops is None else flops / n), (None if nbytes is None else nbytes / n)


def rollout_profile(backend: str, n: int, steps: int = 100, top: int = 12) -> list[dict]:
    """Where one control step of the closed loop spends its time: JAX's profiler trace of one
    rollout of `steps` control periods over n thesis members. The first row sums it up: wall
    time per step, device time per step (GPU kernels and copies, or CPU thunks summed over
    threads), kernels launched per step, and XLA's flops and bytes per member of one step
    compiled alone (with the bandwidth those bytes would need at the measured device time). The
    other rows split the device time by (named scope, kind of op)."""
    from rcm_jax.loop import sim

    batch = thesis_members(n, steps * 1e-3, backend)
    args = (sim.inputs_for(batch), batch)  # the program `sim.simulate_batch` runs
    compiled = sim.run_batch_jit.lower(*args, False).compile()
    ops = _hlo_ops(compiled.as_text())
    _, wall, _ = timed(compiled, *args, repeats=1)
    events, pids = _trace(compiled, args, repeats=1, warm=True)  # `timed` ran it
    dev = _device_events(events, pids, ops)
    if not dev:
        raise RuntimeError(f"rollout_profile: no device work of the {backend} rollout in the trace")
    total, count = _by_scope(dev, ops)
    n_steps = batch.n_steps
    dev_us = sum(us for _, us in dev) / n_steps
    flops, nbytes = _step_cost(backend, n)
    rows = [
        dict(
            part="rollout profile",
            backend=backend,
            batch=n,
            steps=n_steps,
            scope="(one control step)",
            op="all",
            kernels_per_step=len(dev) / n_steps,
            wall_us_per_step=wall * 1e6 / n_steps,
            device_us_per_step=dev_us,
            share=1.0,
            step_flops_per_member=flops,
            step_bytes_per_member=nbytes,
            GB_per_s_needed=None if nbytes is None else nbytes * n / (dev_us * 1e3),
        )
    ]
    for (scope, kind), us in _top(total, count, top):
        rows.append(
            dict(
                part="rollout profile",
                backend=backend,
                batch=n,
                steps=n_steps,
                scope=scope,
                op=kind,
                kernels_per_step=count[(scope, kind)] / n_steps,
                device_us_per_step=us / n_steps,
                share=us / sum(total.values()),
            )
        )
    return rows


def _cost(program, key: str) -> float | None:
    """`key` ("flops", "bytes accessed") of a lowered or compiled program's XLA cost analysis;
    None where not reported."""
    try:
        cost = program.cost_analysis()
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None
    if isinstance(cost, list):
        cost = cost[0] if cost else None
    return None if not cost or key not in cost else float(cost[key])


_COMPILE_SNIPPET = """
import time, jax
t0 = time.perf_counter()
{body}
print("FIRST_RESULT_S", time.perf_counter() - t0)
"""
_COMPILE_BODIES = {
    "demo kinematic rollout (first figure of make demo)": (
        "from rcm_jax import experiments as e\n"
        "p = e.lwr4plus(); sc = e.thesis_kinematic_scenario(p, e.thesis_scenario_table(), "
        "K_range=5.0)\n"
        "jax.block_until_ready(e._simulate(p, sc.gains, sc.q0, sc.lam0, sc.schedule, sc.dt, "
        "sc.n_steps, 1, e.ControlOptions(), True))"
    ),
    "demo closed-loop rollout (model backend, 10 s)": (
        "from rcm_jax import sim\nfrom rcm_jax.loop.scenario import make_scenario\n"
        "sc = make_scenario({'force': {'kind': 'sine', 'amplitude': 2.0}, 'timing': "
        "{'duration': 10.0}})\njax.block_until_ready(sim.simulate(sc))"
    ),
}


def time_to_first_result() -> list[dict]:
    """Wall time from a fresh interpreter (imports excluded) to the first demo rollout's result:
    tracing + compilation + run, each in its own subprocess so no cache helps."""
    import os
    import subprocess
    import sys

    rows = []
    for name, body in _COMPILE_BODIES.items():
        code = _COMPILE_SNIPPET.format(body=body)
        env = dict(os.environ)
        out = subprocess.run(
            [sys.executable, "-c", "import rcm_jax, jax.numpy\n" + code],
            capture_output=True,
            text=True,
            env=env,
            timeout=900,
        )
        value = None
        for line in out.stdout.splitlines():
            if line.startswith("FIRST_RESULT_S"):
                value = float(line.split()[1])
        if value is None:
            raise RuntimeError(f"bench compile: {name} failed:\n{out.stderr[-2000:]}")
        rows.append(dict(part="compile", rollout=name, first_result_s=value))
    return rows


def format_table(rows: list[dict]) -> list[str]:
    if not rows:
        return []
    keys = list(dict.fromkeys(k for r in rows for k in r))

    def fmt(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    return [
        "| " + " | ".join(keys) + " |",
        "|" + "---|" * len(keys),
        *("| " + " | ".join(fmt(r.get(k)) for k in keys) + " |" for r in rows),
    ]


PARTS = (
    "rollout",
    "grad",
    "memory",
    "kernels",
    "reference",
    "compile",
    "profile",
    "rollout-profile",
)


def _ints(text: str, name: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{name}: expected comma-separated integers, got {text!r}") from None
    if not vals or min(vals) < 1:
        raise ValueError(f"{name}: expected positive integers, got {text!r}")
    return vals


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

    if "rollout" in parts:
        for b in backends:
            for n in _ints(args.sizes if b == "model" else args.mjx_sizes, "--sizes"):
                add("rollout", rollout_throughput(b, n, args.duration, args.repeats))
    grad_backends = [b for b in (args.grad_backends or args.backends).split(",") if b]
    if "grad" in parts:
        for b in grad_backends:
            for n in _ints(args.grad_sizes, "--grad-sizes"):
                for remat in args.remat.split(","):
                    add(
                        "grad",
                        gradient_throughput(
                            b, n, args.grad_duration, max(1, args.repeats - 1), remat
                        ),
                    )
    if "memory" in parts:
        for b in grad_backends:
            for remat in args.remat.split(","):
                add(
                    "memory",
                    gradient_throughput(
                        b, args.mem_batch, args.mem_duration, remat=remat, run=False
                    ),
                )
    if "kernels" in parts:
        from rcm_jax.apps.bench import reference as bench_ref

        threads = cpu_count()
        for n in _ints(args.kernel_sizes, "--kernel-sizes"):
            for k in KERNELS:
                for x64 in (True, False):
                    add("kernels", kernel_throughput(k, n, x64, args.repeats))
            for row in bench_ref.kernel_references(n, threads, args.repeats):
                add("kernels", row)
    if "reference" in parts:
        from rcm_jax.apps.bench import reference as bench_ref

        for n in _ints(args.ref_sizes, "--ref-sizes"):
            add(
                "reference",
                bench_ref.reference_throughput(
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
    if "compile" in parts:
        for row in time_to_first_result():
            add("compile", row)
    return report()


def _best(rows, **match):
    got = [r for r in rows if all(str(r.get(k)) == str(v) for k, v in match.items())]
    return got


def targets(sections: dict) -> list[str]:
    """The issue's targets, each checked against the rows measured in this run (or 'not
    measured in this run')."""
    out = []
    gpu = jax.default_backend() == "gpu"
    kern = sections.get("kernels", [])
    for kernel in ("rnea", "mass_matrix"):
        for n in sorted({r["batch"] for r in kern}):
            ours = [
                r
                for r in kern
                if r["kernel"] == kernel
                and r["batch"] == n
                and r["impl"].startswith("rcm_jax")
                and r["dtype"] == "float64"
            ]
            refs = [
                r
                for r in kern
                if r["kernel"] == kernel and r["batch"] == n and r["impl"].startswith("Pinocchio")
            ]
            if ours and refs:
                a = max(ours, key=lambda r: r["calls_per_s"])
                b = max(refs, key=lambda r: r["calls_per_s"])
                ratio = a["calls_per_s"] / b["calls_per_s"]
                verdict = "met" if ratio >= 1 else "MISSED"
                line = (
                    f"- {kernel}, batch {n}, float64: {a['impl']} {a['calls_per_s']:.3g}/s vs "
                    f"{b['impl']} ({b['threads']} threads) {b['calls_per_s']:.3g}/s: "
                    f"ratio {ratio:.2f} (target >= 1 on the CPU: {verdict if not gpu else 'n/a'})"
                )
                if a.get("flops_per_call") and a.get("GFLOP_per_s"):
                    line += (
                        f"; XLA counts {a['flops_per_call']:.0f} flops a call, run at "
                        f"{a['GFLOP_per_s']:.2g} GFLOP/s"
                    )
                out.append(line)
    roll = sections.get("rollout", [])
    ref = sections.get("reference", [])
    best_ref = max(ref, key=lambda r: r["env_steps_per_s"]) if ref else None
    for backend, goal in (("mjx", 1e7), ("model", 1e8)):
        big = [r for r in roll if r["backend"] == backend and r["batch"] >= 16384]
        if big:
            r = max(big, key=lambda r: r["env_steps_per_s"])
            line = (
                f"- {backend} closed loop, batch {r['batch']}: {r['env_steps_per_s']:.3g} "
                f"env-steps/s (GPU target {goal:.0e}: "
                f"{'met' if r['env_steps_per_s'] >= goal else 'MISSED'})"
            )
            if best_ref:
                ratio = r["env_steps_per_s"] / best_ref["env_steps_per_s"]
                line += (
                    f"; {ratio:.3g} x the CPU reference ({best_ref['env_steps_per_s']:.3g}/s on "
                    f"{best_ref['threads']} processes; target >= 50: "
                    f"{'met' if ratio >= 50 else 'MISSED'})"
                )
            out.append(line)
        elif roll:
            out.append(f"- {backend} closed loop at batch >= 16384: not measured in this run")
    for g in sections.get("grad", []):
        fwd = [r for r in roll if r["backend"] == g["backend"] and r["batch"] == g["batch"]]
        line = (
            f"- gradient, {g['backend']}, batch {g['batch']}, {g['steps']} steps "
            f"(remat {g['remat']}): {g['env_steps_per_s']:.3g} env-steps/s"
        )
        if fwd:
            ratio = g["env_steps_per_s"] / fwd[0]["env_steps_per_s"]
            line += (
                f", {ratio:.2f} x forward (target >= 0.25: {'met' if ratio >= 0.25 else 'MISSED'})"
            )
        if g.get("program_GB") is not None:
            line += f"; XLA buffers {g['program_GB']:.3g} GB"
        if g.get("device_peak_GB") is not None:
            line += f", device peak {g['device_peak_GB']:.3g} GB"
        if g["steps"] >= 10000 and g["batch"] >= 1024:
            mem = g.get("device_peak_GB") or g.get("program_GB")
            if mem is not None:
                line += f" (10 s x 1024 in 16 GB: {'met' if mem <= 16 else 'MISSED'})"
        out.append(line)
    for g in sections.get("memory", []):
        if g.get("program_GB") is not None:
            ok = g["program_GB"] <= 16
            out.append(
                f"- gradient memory, {g['backend']}, batch {g['batch']}, {g['steps']} steps "
                f"(remat {g['remat']}): XLA buffers {g['program_GB']:.3g} GB on "
                f"{jax.default_backend()} (target: 10 s x 1024 in 16 GB: "
                f"{'met' if ok or g['steps'] < 10000 else 'MISSED'})"
            )
    for c in sections.get("compile", []):
        out.append(
            f"- time to first result, {c['rollout']}: {c['first_result_s']:.3g} s "
            f"(CPU target < 30 s: {'met' if c['first_result_s'] < 30 else 'MISSED'})"
        )
    return out or ["- no targets apply to the parts run"]

"""Where a program's device time goes: JAX's profiler trace of a few calls, its device work
picked out (GPU streams, or the CPU thunks of the program's HLO instructions) and summed by
(named scope, kind of op), using the instruction table of `rcm_jax.apps.bench.xla_program`.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import re
import tempfile

import jax

from rcm_jax.apps.bench.xla_program import op_class, pass_of, scope_of


def profile_trace(compiled, args, repeats: int, warm: bool = False) -> tuple[list[dict], dict]:
    """JAX's profiler trace of `repeats` calls of `compiled(*args)` (after one untimed call,
    unless `warm`: it has run already): (complete events of the device's lines, {pid: process
    name})."""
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
    keep = device_threads(pids, names["thread_name"])
    complete = [e for e in events if e.get("ph") == "X"]
    if keep is not None:
        complete = [e for e in complete if (e.get("pid"), e.get("tid")) in keep]
    return complete, pids


# Lines a GPU trace derives from the stream events (one event per module, op, step or scope):
# summing them with the streams would count the same time twice.
DERIVED_LINES = ("XLA Modules", "XLA Ops", "Steps", "TensorFlow", "Framework", "Source", "Launch")


def device_threads(pids: dict, threads: dict) -> set | None:
    """(pid, tid) of the GPU's stream lines (kernels, copies) in a trace, or None on a trace
    with no GPU process (the CPU: keep everything, `device_events` picks the thunks). Lines
    named "Stream ..." where there are any, else every line of a GPU process but the derived ones
    (None too where the GPU's lines are not named)."""
    gpu = {pid for pid, name in pids.items() if "GPU" in name}
    if not gpu:
        return None
    lines = {key: name for key, name in threads.items() if key[0] in gpu}
    if not lines:  # no line named: keep every event (`device_events` keeps the GPU's)
        return None
    streams = {key for key, name in lines.items() if name.startswith("Stream")}
    if streams:
        return streams
    return {key for key, name in lines.items() if not name.startswith(DERIVED_LINES)}


def device_events(events, pids, ops) -> list[tuple[str, float]]:
    """(HLO instruction or event name, duration us) of the work the device did: on a GPU every
    event on a GPU stream (kernels, copies; a kernel is named by its HLO op, or by the fusion
    whose name it carries), on the CPU the thunks of the program's HLO instructions (`ops`, of
    `xla_program.hlo_ops`)."""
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


def by_scope(events, ops, passes: bool = False) -> tuple[collections.Counter, collections.Counter]:
    """({(named scope, kind of op): summed us}, {same key: events}) of `device_events`; with
    `passes`, keys (pass of a gradient (`xla_program.pass_of`), named scope, kind of op)."""
    total = collections.Counter()
    count = collections.Counter()
    for name, us in events:
        if name in ops:
            opcode, op_name = ops[name]
            key = (scope_of(op_name), op_class(name, opcode))
            if passes:
                key = (pass_of(op_name), *key)
        else:
            if name.startswith("command_buffer"):  # kernels XLA launched as one CUDA graph
                key = ("-", "CUDA graph (command buffer)")
            else:  # a copy or an event XLA did not name after an instruction
                key = ("-", re.sub(r"[\s_]*\d+$", "", name)[:40] or "?")
            if passes:
                key = ("-", *key)
        total[key] += us
        count[key] += 1
    return total, count


REST = ("(rest)", "-")  # the key of the row that sums up everything below the top rows


def top_rows(total: collections.Counter, count: collections.Counter, top: int):
    """[(key, us)] of the `top` largest keys of `by_scope`, then one `REST` row summing the
    others (its event count added to `count`)."""
    ranked = total.most_common()
    if len(ranked) > top:
        rest = ranked[top:]
        key = REST + ("-",) * (len(rest[0][0]) - len(REST))  # ("(rest)", "-", ...) as long
        ranked = ranked[:top] + [(key, sum(us for _, us in rest))]
        count[key] = sum(count[k] for k, _ in rest)
    return ranked

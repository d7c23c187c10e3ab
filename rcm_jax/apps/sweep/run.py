"""`run_sweep`: run (or resume) a sweep into its result store, chunk by chunk.

The loop: read or start the store's meta.json, skip the chunks already on disk, build each
remaining chunk's member scenarios, run it as one compiled call, write its chunk file and the
rebuilt members.csv, and at the end arrays.npz. Only the primary process (index 0) writes.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import jax

from rcm_jax.apps.sweep import execute, store
from rcm_jax.apps.sweep.members import member_scenario, member_seeds
from rcm_jax.apps.sweep.progress import Progress
from rcm_jax.apps.sweep.spec import Sweep, points
from rcm_jax.loop import progress


def run_sweep(
    sweep: Sweep,
    out: str | Path | None = None,
    chunk: int | None = None,
    max_chunks: int | None = None,
    n_devices: int | None = None,
    log=print,
    stream=None,
) -> dict:
    """Run (or resume) `sweep` into `out` (default results/<name>). Returns a summary dict.

    `max_chunks` stops after that many chunks of this call (a stand-in for an interruption).
    """
    if sweep.distributed:
        jax.distributed.initialize()
    out = Path(out) if out is not None else Path("results") / sweep.name
    n_dev = n_devices or jax.device_count()
    primary = jax.process_index() == 0
    meta_path = out / "meta.json"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        size = store.check_resumable(out, meta, sweep, chunk)
    else:
        size = chunk or execute.default_chunk(sweep, n_dev)
        meta = None
    n = sweep.n_members
    n_chunks = math.ceil(n / size)
    if primary:
        (out / "chunks").mkdir(parents=True, exist_ok=True)
        (out / "sweep.toml").write_text(sweep.text)
        if sweep.gains_text is not None:
            (out / "gains.toml").write_text(sweep.gains_text)
    done = store.done_chunks(out, n_chunks)
    if meta is None:
        meta = store.new_meta(sweep, size, n_chunks)
    pts = points(sweep)
    tim = sweep.base["timing"]
    n_steps = round(tim["duration"] / tim["dt"])
    run = store.run_record(n_dev)
    meta["runs"].append(run)
    if primary:  # the chunk size is on disk before any chunk is: a resume reads the same one
        store.write_meta(meta_path, meta)
    for ci in sorted(done):
        store.check_chunk(out, ci, size, n)
    inputs = execute.chunk_inputs(sweep, size, n_dev)
    trace_t = inputs.trace_idx * tim["dt"] * tim["log_every"]
    bar = Progress(sweep.name, n_chunks, len(done), size, n_steps, stream=stream)
    todo = [i for i in range(n_chunks) if i not in done]
    if done:
        log(f"sweep {sweep.name}: resuming, {len(done)} of {n_chunks} chunks already in {out}")
    first = True
    ran = 0
    t_call = time.perf_counter()
    progress.set_reporter(bar.draw)
    try:
        for ci in todo:
            if max_chunks is not None and ran >= max_chunks:
                break
            t0 = time.perf_counter()
            idx = list(range(ci * size, min(n, (ci + 1) * size)))
            seeds = member_seeds(sweep.seed, idx)
            members = [
                member_scenario(sweep.base, pts[i], seed, i)
                for i, seed in zip(idx, seeds, strict=True)
            ]
            progress.set_reporter(lambda f: bar.draw(min(f, 1.0)))
            m, kept = execute.run_chunk(inputs, members)
            if primary:
                arrays = store.chunk_arrays(idx, seeds, m, kept, trace_t)
                store.save_npz(store.chunk_path(out, ci), arrays)
                store.write_table(sweep, out, n_chunks)
            bar.chunk_done(time.perf_counter() - t0, first)
            first = False
            ran += 1
            run["chunks_done"] += 1
            run["wall_s"] = time.perf_counter() - t_call
            if primary:
                meta["updated"] = store.now()
                store.write_meta(meta_path, meta)
    finally:
        progress.set_reporter(None)
    complete = len(store.done_chunks(out, n_chunks)) == n_chunks
    if primary:
        meta["complete"] = complete
        if bar.env_steps_per_s is not None:
            run["env_steps_per_s"] = bar.env_steps_per_s
        store.write_meta(meta_path, meta)
        if complete:
            store.write_arrays(out, n_chunks)
    n_done = len(store.done_chunks(out, n_chunks))
    log(
        f"sweep {sweep.name}: {n_done}/{n_chunks} chunks in {out}"
        + ("" if complete else " (incomplete: run again to resume)")
    )
    return dict(out=out, complete=complete, chunks=n_chunks, ran=ran, chunk=size, run=run)

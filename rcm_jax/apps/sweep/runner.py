"""`run_sweep`: run (or resume) a sweep into its result store, chunk by chunk: each remaining
chunk's member scenarios run as one compiled call, then its chunk file and the rebuilt
members.csv are written (at the end arrays.npz). Only the primary process (index 0) writes.
"""

from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path

import jax

from rcm_jax.apps.files import atomic_write, check_output_dir, store_lock
from rcm_jax.apps.runtime import RunInterruptedError
from rcm_jax.apps.sweep import execute, store
from rcm_jax.apps.sweep.members import member_scenario, member_seeds
from rcm_jax.apps.sweep.spec import Sweep, points
from rcm_jax.apps.terminal import SweepBar
from rcm_jax.loop import budget, progress
from rcm_jax.loop.inputs import InputError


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

    The store is locked for the call (`rcm_jax.apps.files.store_lock`); its chunks are checked
    and its meta.json rebuilt before anything runs (`rcm_jax.apps.sweep.store`). `max_chunks`
    stops after that many chunks of this call (a stand-in for an interruption). Ctrl-C raises
    `rcm_jax.apps.runtime.RunInterruptedError`, saying what was kept.
    """
    for option, value, low in (("--chunk", chunk, 1), ("--max-chunks", max_chunks, 0)):
        if value is not None and (
            isinstance(value, bool) or not isinstance(value, int) or value < low
        ):
            raise InputError(f"{option}: expected an integer >= {low}, got {value!r}")
    if sweep.distributed:
        jax.distributed.initialize()
    out = check_output_dir(out if out is not None else Path("results") / sweep.name)
    primary = jax.process_index() == 0
    with store_lock(out, "sweep store") if primary else contextlib.nullcontext():
        return _run_locked(sweep, out, chunk, max_chunks, n_devices, log, stream, primary)


def _run_locked(sweep, out, chunk, max_chunks, n_devices, log, stream, primary) -> dict:
    n_dev = n_devices or jax.device_count()
    n = sweep.n_members
    chunk = min(chunk, n) if chunk is not None else None  # never more members than the sweep
    meta_path = out / "meta.json"
    if primary:  # only the lock holder reads, repairs and judges the store
        meta = store.read_meta(out, log=log)
        size = store.check_resumable(out, meta, sweep) if meta is not None else None
        size, trusted = store.scan_chunks(out, sweep, size, log=log)
        store.check_chunk_size(out, size, chunk)  # without meta.json: the chunks' own size
    else:
        meta, size, trusted = None, None, {}
    size, trusted = _agree(size, trusted)
    if size is None:
        size = chunk or execute.default_chunk(sweep, n_dev)
    chunk_bytes = 3 * size * budget.trajectory_bytes(sweep.base["timing"])  # as per_member_bytes
    if chunk_bytes > sweep.limits.max_bytes:
        raise InputError(
            f"{out}: a chunk of {size} members needs about {chunk_bytes / 1e9:.3g} GB of device "
            f"memory, above the limit of {sweep.limits.max_bytes / 1e9:.3g} GB; choose a smaller "
            "--chunk (or sweep.chunk), or raise --max-gb"
        )
    n_chunks = math.ceil(n / size)
    meta = store.rebuilt_meta(meta, sweep, size, n_chunks, trusted)
    pts = points(sweep)
    tim = sweep.base["timing"]
    run = store.run_record(n_dev)
    meta["runs"].append(run)
    if primary:  # the chunk size is on disk before any chunk is: a resume reads the same one
        store.set_aside_stale(out, sweep, trusted, n_chunks, log=log)
        (out / "chunks").mkdir(parents=True, exist_ok=True)
        atomic_write(out / "sweep.toml", sweep.text)
        if sweep.gains_text is not None:
            atomic_write(out / "gains.toml", sweep.gains_text)
        store.write_meta(meta_path, meta)
    done = set(trusted)
    rows: dict = {}  # members.csv rows of the chunks read so far
    inputs = execute.chunk_inputs(sweep, size, n_dev)
    trace_t = inputs.trace_idx * tim["dt"] * tim["log_every"]
    n_steps = round(tim["duration"] / tim["dt"])
    bar = SweepBar(sweep.name, n_chunks, len(done), size, n_steps, stream=stream)
    if done:
        log(f"sweep {sweep.name}: resuming, {len(done)} of {n_chunks} chunks already in {out}")
    ran = 0
    t_call = time.perf_counter()
    progress.set_reporter(bar.draw)
    try:
        for ci in [i for i in range(n_chunks) if i not in done]:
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
            done.add(ci)
            if primary:
                arrays = store.chunk_arrays(idx, seeds, m, kept, trace_t)
                prov = store.chunk_provenance(sweep, ci, size, run["id"])
                store.save_chunk(store.chunk_path(out, ci), arrays, prov)
                rows[ci] = store.chunk_rows(sweep, arrays, pts)
                store.write_table(sweep, out, done, rows)
            bar.chunk_done(time.perf_counter() - t0, ran == 0)
            ran += 1
            run["chunks_done"] += 1
            run["wall_s"] = time.perf_counter() - t_call
            if primary:
                meta["updated"] = store.now()
                meta["done_chunks"] = sorted(done)
                store.write_meta(meta_path, meta)
    except KeyboardInterrupt:
        raise RunInterruptedError(
            f"sweep {sweep.name}: interrupted; {len(done)} of {n_chunks} chunks are kept in {out}; "
            "run the same command again to resume"
        ) from None
    finally:
        progress.set_reporter(None)
    complete = len(done) == n_chunks
    if primary:
        meta["complete"] = complete
        if bar.env_steps_per_s is not None:
            run["env_steps_per_s"] = bar.env_steps_per_s
        store.write_meta(meta_path, meta)
        if done:  # rebuilt from the chunks: a deleted or edited members.csv is repaired
            store.write_table(sweep, out, done, rows)
        if complete:
            store.write_arrays(out, done)
    log(
        f"sweep {sweep.name}: {len(done)}/{n_chunks} chunks in {out}"
        + ("" if complete else " (incomplete: run again to resume)")
    )
    if primary and done and (note := store.summary_note(out, done, sweep)):
        log(f"sweep {sweep.name}: {note}")
    return dict(out=out, complete=complete, chunks=n_chunks, ran=ran, chunk=size, run=run)


def _agree(size, trusted):
    """(chunk size, trusted chunks) as process 0 found them, on every process of a multi-host
    run (the others neither read nor repair the store), so that all run the same chunks."""
    if jax.process_count() == 1:
        return size, trusted
    import numpy as np
    from jax.experimental import multihost_utils

    mask = np.zeros(int(2**20), np.int8)  # up to 2**20 chunks
    mask[list(trusted)] = 1
    got = multihost_utils.broadcast_one_to_all(
        {"size": np.int64(size if size is not None else -1), "mask": mask}
    )
    if jax.process_index() == 0:
        return size, trusted
    size = int(got["size"])
    trusted = {int(i): None for i in np.flatnonzero(np.asarray(got["mask"]))}
    return (size if size > 0 else None), trusted

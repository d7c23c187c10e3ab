"""`run_sweep`: run (or resume) a sweep into its result store, chunk by chunk: each remaining
chunk's member scenarios run as one compiled call, then its chunk file and the rebuilt
members.csv are written (at the end arrays.npz).

Several processes (`rcm_jax.apps.cluster`) share one store on a folder they all see: process 0
locks, checks and repairs it and tells the others its chunk size, trusted chunks and run id;
then they leave the group and each runs every N-th remaining chunk on its own devices, writing
its own chunk files (one writer per chunk). members.csv and meta.json are rebuilt from the
chunks on disk by each process when it ends, in turn; the last one writes arrays.npz. A
process that dies loses only its unfinished chunks; the others finish theirs, and running the
command again (with any number of processes) computes only what is missing.
"""

from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path

import jax

from rcm_jax.apps import cluster
from rcm_jax.apps.files import atomic_write, brief_lock, check_output_dir, shared_lock, store_lock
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
        cluster.join(what="sweep.distributed = true")
    out = check_output_dir(out if out is not None else Path("results") / sweep.name)
    with contextlib.ExitStack() as held:
        return _run_locked(sweep, out, chunk, max_chunks, n_devices, log, stream, held)


def _prepare(sweep, out, chunk, n_dev, log, held):
    """Process 0's part before any chunk runs: lock the store (`store_lock`, then the workers'
    lock, `shared_lock`), read and repair it; (meta, chunk size, trusted chunks)."""
    held.enter_context(store_lock(out, "sweep store"))
    held.enter_context(shared_lock(out, "sweep store", first=True))
    meta = store.read_meta(out, log=log)
    size = store.check_resumable(out, meta, sweep) if meta is not None else None
    size, trusted = store.scan_chunks(out, sweep, size, log=log)
    store.check_chunk_size(out, size, chunk)  # without meta.json: the chunks' own size
    if size is None:
        size = chunk or execute.default_chunk(sweep, n_dev)
    return meta, size, trusted


def _run_locked(sweep, out, chunk, max_chunks, n_devices, log, stream, held) -> dict:
    index, count = jax.process_index(), jax.process_count()
    primary = index == 0
    n_dev = n_devices or jax.local_device_count()
    n = sweep.n_members
    chunk = min(chunk, n) if chunk is not None else None  # never more members than the sweep
    meta_path = out / "meta.json"
    run = store.run_record(n_dev)
    meta, size, trusted, refused = None, None, {}, None
    if primary:  # only process 0 reads, repairs and judges the store
        try:
            meta, size, trusted = _prepare(sweep, out, chunk, n_dev, log, held)
        except (ValueError, OSError) as err:
            refused = err
    size, trusted, run["id"], why = _agree(size, trusted, run["id"], refused)
    if refused is not None:
        raise refused
    if why is not None:
        raise InputError(f"{out}: process 0 of this run refused the store: {why}")
    if not primary:
        held.enter_context(shared_lock(out, "sweep store"))
    cluster.leave()  # from here each process runs its own chunks
    if count > 1:
        log(f"sweep {sweep.name}: process {index} of {count}")
    chunk_bytes = 3 * size * budget.trajectory_bytes(sweep.base["timing"])  # as per_member_bytes
    if chunk_bytes > sweep.limits.max_bytes:
        raise InputError(
            f"{out}: a chunk of {size} members needs about {chunk_bytes / 1e9:.3g} GB of device "
            f"memory, above the limit of {sweep.limits.max_bytes / 1e9:.3g} GB; choose a smaller "
            "--chunk (or sweep.chunk), or raise --max-gb"
        )
    n_chunks = math.ceil(n / size)
    meta = store.rebuilt_meta(meta, sweep, size, n_chunks, trusted) if primary else None
    pts = points(sweep)
    tim = sweep.base["timing"]
    if primary:  # the chunk size is on disk before any chunk is: a resume reads the same one
        meta["runs"].append(run)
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
    mine = [i for i in range(n_chunks) if i not in done][index::count]
    bar = SweepBar(sweep.name, len(mine) + len(done), len(done), size, n_steps, stream=stream)
    if done:
        log(f"sweep {sweep.name}: resuming, {len(done)} of {n_chunks} chunks already in {out}")
    ran = 0
    t_call = time.perf_counter()
    progress.set_reporter(bar.draw)
    try:
        for ci in mine:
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
            arrays = store.chunk_arrays(idx, seeds, m, kept, trace_t)
            prov = store.chunk_provenance(sweep, ci, size, run["id"])
            store.save_chunk(store.chunk_path(out, ci), arrays, prov)
            rows[ci] = store.chunk_rows(sweep, arrays, pts)
            if primary:
                with _turn(out, count):
                    store.write_table(sweep, out, done, rows)
            bar.chunk_done(time.perf_counter() - t0, ran == 0)
            ran += 1
            run["chunks_done"] += 1
            run["wall_s"] = time.perf_counter() - t_call
            if primary:
                meta["updated"] = store.now()
                meta["done_chunks"] = sorted(done)
                with _turn(out, count):
                    store.write_meta(meta_path, meta)
    except KeyboardInterrupt:
        raise RunInterruptedError(
            f"sweep {sweep.name}: interrupted; {len(done)} of {n_chunks} chunks are kept in {out}; "
            "run the same command again to resume"
        ) from None
    finally:
        progress.set_reporter(None)
    if bar.env_steps_per_s is not None:
        run["env_steps_per_s"] = bar.env_steps_per_s
    share_done = all(i in done for i in mine)
    with _turn(out, count):
        if count > 1:  # the others' chunks too: what is on disk now, checked again
            _, found = store.scan_chunks(out, sweep, size, log=log)
            done |= set(found)
            if not primary:  # process 0's record of the runs, progress recounted
                meta = store.read_meta(out, log=log) or store.rebuilt_meta(
                    None, sweep, size, n_chunks, found
                )
            meta = store.rebuilt_meta(meta, sweep, size, n_chunks, found)
            if primary:
                meta["runs"][-1] = run
        complete = len(done) == n_chunks
        wrote = complete and not (count > 1 and (out / "arrays.npz").exists())
        meta["complete"] = complete
        store.write_meta(meta_path, meta)
        if done:  # rebuilt from the chunks: a deleted or edited members.csv is repaired
            store.write_table(sweep, out, done, rows)
        if wrote:
            store.write_arrays(out, done)
    who = f"sweep {sweep.name}" + (f" (process {index} of {count})" if count > 1 else "")
    rest = "" if complete else " (incomplete: run again to resume)"
    if count > 1 and not complete and share_done:
        rest = f" (this process's {len(mine)} done; the others finish the rest)"
    log(f"{who}: {len(done)}/{n_chunks} chunks in {out}{rest}")
    if (wrote or (count == 1 and done)) and (note := store.summary_note(out, done, sweep)):
        log(f"sweep {sweep.name}: {note}")
    return dict(out=out, complete=complete, chunks=n_chunks, ran=ran, chunk=size, run=run) | dict(
        share_done=share_done, wrote_arrays=wrote
    )


def _turn(out, count):
    """The shared files' lock (`brief_lock`) when several processes write the store."""
    return brief_lock(out) if count > 1 else contextlib.nullcontext()


def _agree(size, trusted, run_id: str, refused):
    """(chunk size, trusted chunks, run id, process 0's refusal or None) as process 0 found
    them, on every process of a group (the others neither read nor repair the store), so that
    all run the same chunks and stamp them with one run id."""
    if jax.process_count() == 1:
        return size, trusted, run_id, None
    import numpy as np

    def text(s: str, n: int):
        b = np.zeros(n, np.uint8)
        raw = s.encode()[:n]
        b[: len(raw)] = np.frombuffer(raw, np.uint8)
        return b

    mask = np.zeros(int(2**20), np.int8)  # up to 2**20 chunks
    mask[list(trusted)] = 1
    why = "" if refused is None else " ".join(str(refused).split())
    got = cluster.broadcast(
        {
            "size": np.int64(size if size is not None else -1),
            "mask": mask,
            "run": text(run_id, 64),
            "why": text(why, 512),
        }
    )
    if jax.process_index() == 0:
        return size, trusted, run_id, None
    why = bytes(got["why"]).rstrip(b"\0").decode(errors="replace") or None
    run_id = bytes(got["run"]).rstrip(b"\0").decode()
    trusted = {int(i): None for i in np.flatnonzero(got["mask"])}
    return int(got["size"]), trusted, run_id, why

"""The sweep's result store: chunk files, members.csv, arrays.npz and meta.json.

Layout of `results/<name>/`: `sweep.toml` (the file as run), `gains.toml` (a merged gains
fragment, if any), `meta.json` (file hash, code hash, versions, device, git revision, seed,
progress), `chunks/chunk_NNNNN.npz` (one per completed chunk: index, seed, metric_*, trace_*,
trace_t), and, rebuilt from the chunks, `members.csv` (one row per member: index, varied values,
seed, every metric, diverged) and, once complete, `arrays.npz` (index, t and the traces of every
member). Every file is written atomically (`rcm_jax.apps.files.atomic_write`).
"""

from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path

import jax
import numpy as np

from rcm_jax.apps import provenance
from rcm_jax.apps.files import atomic_write
from rcm_jax.apps.sweep.spec import METRIC_FIELDS, Sweep, load_sweep, metric_columns, points


def now() -> str:
    """The local time as meta.json records it."""
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def chunk_path(out: Path, i: int) -> Path:
    return Path(out) / "chunks" / f"chunk_{i:05d}.npz"


def save_npz(path: Path, arrays: dict) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write(path, buf.getvalue())


def write_meta(path: Path, meta: dict) -> None:
    atomic_write(path, (json.dumps(meta, indent=2) + "\n").encode())


def new_meta(sweep: Sweep, chunk: int, n_chunks: int) -> dict:
    """meta.json of a new store (its runs are appended by each call of `run_sweep`)."""
    return dict(
        sweep=sweep.name,
        sweep_hash=sweep.digest,
        code_hash=provenance.code_digest(*provenance.SWEEP_CODE),
        seed=sweep.seed,
        n_members=sweep.n_members,
        chunk=chunk,
        n_chunks=n_chunks,
        varied=[a.field for a in sweep.axes],
        created=now(),
        runs=[],
    )


def run_record(n_devices: int) -> dict:
    """The record of one call of `run_sweep` in meta.json's runs (progress filled in later)."""
    return dict(
        started=now(),
        device=f"{jax.device_count()} x {jax.devices()[0].device_kind} ({jax.default_backend()})",
        devices_used=n_devices,
        processes=jax.process_count(),
        git_revision=provenance.git_revision(),
        versions=provenance.versions(),
        chunks_done=0,
        wall_s=0.0,
    )


def check_resumable(out: Path, meta: dict, sweep: Sweep, chunk: int | None) -> int:
    """The chunk size of an existing store `out` (meta.json `meta`) that `sweep` may resume;
    ValueError if it holds another sweep file's results, other code's, or another chunk size."""
    if meta.get("sweep_hash") != sweep.digest:
        raise ValueError(
            f"{out}: holds results of a different sweep file (hash {meta.get('sweep_hash')}, "
            f"this file {sweep.digest}); use another --out or remove the directory"
        )
    if meta.get("code_hash") != (this_code := provenance.code_digest(*provenance.SWEEP_CODE)):
        raise ValueError(
            f"{out}: was computed by other rcm_jax code (code hash {meta.get('code_hash')}, "
            f"this code {this_code}); resuming would mix results of two "
            "versions: use another --out or remove the directory"
        )
    size = int(meta["chunk"])
    if chunk is not None and chunk != size:
        raise ValueError(f"{out}: was run with chunk = {size}; resume with the same chunk")
    return size


def done_chunks(out: Path, n_chunks: int) -> set[int]:
    return {i for i in range(n_chunks) if chunk_path(out, i).exists()}


def check_chunk(out: Path, i: int, chunk: int, n_members: int) -> None:
    """ValueError if chunk file i does not hold exactly its members."""
    with np.load(chunk_path(out, i)) as z:
        want = np.arange(i * chunk, min(n_members, (i + 1) * chunk))
        if not np.array_equal(z["index"], want):
            raise ValueError(
                f"{out / 'chunks'}/chunk_{i:05d}.npz holds members {z['index'].tolist()}, "
                f"expected {want.tolist()}; the store is inconsistent, remove it"
            )


def chunk_arrays(index, seeds, metrics, traces: dict, trace_t) -> dict:
    """The arrays of one chunk file: index (M,), seed (M,), metric_<name> (M, ...) of the
    Metrics `metrics`, trace_<name> (M, T, ...) of `traces`, trace_t (T,) s float64."""
    arrays = {
        "index": np.asarray(index),
        "seed": seeds,
        **{f"metric_{k}": v for k, v in metrics._asdict().items()},
    }
    arrays.update({f"trace_{k}": v for k, v in traces.items()})
    arrays["trace_t"] = np.asarray(trace_t).astype(np.float64)
    return arrays


def load_chunks(out: Path, n_chunks: int) -> list[dict]:
    chunks = []
    for i in range(n_chunks):
        p = chunk_path(out, i)
        if p.exists():
            with np.load(p) as z:
                chunks.append({k: z[k] for k in z.files})
    return chunks


def format_value(v) -> str:
    """A varied value as members.csv writes it (a vector joined by ';', floats by repr)."""
    if isinstance(v, list):
        return ";".join(format_value(x) for x in v)
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_table(sweep: Sweep, out: Path, n_chunks: int):
    """members.csv from the completed chunks: one row per member, sorted by index."""
    chunks = load_chunks(out, n_chunks)
    pts = points(sweep)
    fields = [a.field for a in sweep.axes]
    header = ["index", *fields, "seed", *metric_columns()]
    rows = []
    for c in chunks:
        for j, i in enumerate(c["index"]):
            i = int(i)
            seed = int(c["seed"][j])
            row = [str(i), *(format_value(pts[i][f]) for f in fields), str(seed)]
            for f in METRIC_FIELDS:
                v = c[f"metric_{f}"][j]
                if f == "estimation_rms_axis_rel":
                    row += [repr(float(x)) for x in v]
                elif f == "diverged":
                    row.append(str(bool(v)).lower())
                else:
                    row.append(repr(float(v)))
            rows.append((i, row))
    rows.sort(key=lambda r: r[0])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(r for _, r in rows)
    atomic_write(out / "members.csv", buf.getvalue().encode())


def write_arrays(out: Path, n_chunks: int):
    """arrays.npz: the traces of every member, in index order."""
    chunks = load_chunks(out, n_chunks)
    keys = [k for k in chunks[0] if k.startswith("trace_") and k != "trace_t"]
    order = np.argsort(np.concatenate([c["index"] for c in chunks]))
    arrays = {
        "index": np.concatenate([c["index"] for c in chunks])[order],
        "t": chunks[0]["trace_t"],
    }
    for k in keys:
        arrays[k[len("trace_") :]] = np.concatenate([c[k] for c in chunks])[order]
    save_npz(out / "arrays.npz", arrays)


def read_table(path: str | Path) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of a members.csv, every cell a string."""
    with open(path, newline="") as fh:
        r = list(csv.reader(fh))
    return r[0], r[1:]


def store_sweep(out: str | Path) -> Sweep:
    """The sweep a result directory was made from (its saved sweep.toml)."""
    out = Path(out)
    if not (out / "sweep.toml").exists() or not (out / "meta.json").exists():
        raise FileNotFoundError(f"{out}: not a sweep result directory (no sweep.toml/meta.json)")
    meta = json.loads((out / "meta.json").read_text())
    gains = out / "gains.toml"
    return load_sweep(
        out / "sweep.toml", name=meta["sweep"], gains=gains if gains.exists() else None
    )

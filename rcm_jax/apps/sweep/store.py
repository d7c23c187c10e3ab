"""The sweep's result store (its layout: `rcm_jax.apps.sweep`): chunk files, members.csv,
arrays.npz and meta.json, each written atomically (`rcm_jax.apps.files.atomic_write`). A chunk
file holds index, seed, metric_*, trace_*, trace_t, and its own `__provenance__` and
`__checksum__`; `gains.toml` is the merged gains fragment, if any.

Rules (`scan_chunks`, `read_meta`, `rebuilt_meta`): a chunk is trusted on its own provenance
(the sweep file's hash, the code's hash, its position and chunk size) and checksum, never on
meta.json's word; a damaged chunk (truncated, empty, edited, misplaced) is named, set aside in
`chunks/damaged/` and recomputed; a sound chunk of another sweep file or other code refuses the
store; a damaged meta.json is set aside and meta.json is rebuilt from the chunks, whose progress
it always recounts. `rcm_jax.apps.files.store_lock` keeps a second process out. Over 400 lines
because these rules are one contract: what a chunk must hold, how it is judged, repaired and
recounted, read together.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import secrets
import time
from collections import Counter
from pathlib import Path

import jax
import numpy as np

from rcm_jax.apps import files, provenance
from rcm_jax.apps.sweep.spec import METRIC_FIELDS, Sweep, load_sweep, metric_columns, points
from rcm_jax.loop import safety, schema
from rcm_jax.loop.budget import Limits
from rcm_jax.loop.inputs import InputError, read_text

NO_LIMITS = Limits(math.inf, math.inf, math.inf)
CHUNK_FORMAT = 2  # chunk files carry their provenance and a checksum
PROVENANCE_KEY = "__provenance__"


class ForeignStoreError(ValueError):
    """The store holds results that this sweep file and code did not make (refused: they are
    not deleted)."""


def now() -> str:
    """The local time as meta.json records it."""
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def chunk_path(out: Path, i: int) -> Path:
    return Path(out) / "chunks" / f"chunk_{i:05d}.npz"


def write_meta(path: Path, meta: dict) -> None:
    files.atomic_write(path, (json.dumps(meta, indent=2) + "\n").encode())


def code_hash() -> str:
    return provenance.code_digest(*provenance.SWEEP_CODE)


def run_record(n_devices: int) -> dict:
    """The record of one call of `run_sweep` in meta.json's runs; its `id` is written into
    every chunk the call makes, so that its `chunks_done` is recounted from the chunks."""
    return dict(
        id=f"{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}-{secrets.token_hex(3)}",
        started=now(),
        device=f"{jax.device_count()} x {jax.devices()[0].device_kind} ({jax.default_backend()})",
        devices_used=n_devices,
        processes=jax.process_count(),
        git_revision=provenance.git_revision(),
        versions=provenance.versions(),
        chunks_done=0,
        wall_s=0.0,
    )


def read_meta(out: Path, log=print) -> dict | None:
    """meta.json of the store `out`, or None when there is none; a damaged one (not JSON, not
    a table) is set aside with a line naming it and None comes back (it is rebuilt from the
    chunks)."""
    path = Path(out) / "meta.json"
    if not (path.exists() or path.is_symlink()):
        return None
    try:
        meta = json.loads(read_text(path, max_bytes=None))  # a regular UTF-8 file
        if not isinstance(meta, dict):
            raise ValueError("not a table")
        for key in ("sweep_hash", "code_hash", "chunk", "runs"):
            if key not in meta:
                raise ValueError(f"no {key}")
        if not isinstance(meta["chunk"], int) or isinstance(meta["chunk"], bool):
            raise ValueError("chunk is not an integer")
        if meta["chunk"] < 1:
            raise ValueError("chunk is not a positive integer")
        if not isinstance(meta["runs"], list) or not all(isinstance(r, dict) for r in meta["runs"]):
            raise ValueError("runs is not a list of tables")
    except (ValueError, RecursionError) as err:
        files.set_aside(path, f"damaged ({err})", then="it is rebuilt from the chunks", log=log)
        return None
    return meta


def check_chunk_size(out: Path, size: int | None, chunk: int | None) -> None:
    """ValueError if the store `out`, made with chunks of `size` members (None: not known),
    is resumed with another `--chunk`."""
    if chunk is not None and size is not None and chunk != size:
        raise ValueError(f"{out}: was run with chunk = {size}; resume with the same chunk")


def check_resumable(out: Path, meta: dict, sweep: Sweep) -> int:
    """The chunk size that meta.json `meta` of an existing store `out` says (the chunks' own
    word decides: `scan_chunks`); ValueError if it holds another sweep file's results or other
    code's."""
    if meta.get("sweep_hash") != sweep.digest:
        raise ForeignStoreError(
            f"{out}: holds results of a different sweep file (hash {meta.get('sweep_hash')}, "
            f"this file {sweep.digest}); use another --out or remove the directory"
        )
    if meta.get("code_hash") != (this_code := code_hash()):
        raise ForeignStoreError(
            f"{out}: was computed by other rcm_jax code (code hash {meta.get('code_hash')}, "
            f"this code {this_code}); resuming would mix results of two "
            "versions: use another --out or remove the directory"
        )
    return int(meta["chunk"])


def chunk_provenance(sweep: Sweep, i: int, size: int, run_id: str) -> dict:
    """What a chunk file says about where it came from."""
    prov = dict(format=CHUNK_FORMAT, sweep_hash=sweep.digest, code_hash=code_hash(), chunk=i)
    return prov | dict(chunk_size=size, n_members=sweep.n_members, run=run_id)


def save_chunk(path: Path, arrays: dict, prov: dict) -> None:
    """A chunk file: the arrays, `__provenance__` (JSON) and `__checksum__` (sha256 of both)."""
    files.save_checked_npz(path, arrays, prov, PROVENANCE_KEY)


def read_chunk(path: Path) -> tuple[dict, dict]:
    """(arrays, provenance) of a chunk file whose checksum holds; else DamagedFileError."""
    return files.load_checked_npz(path, PROVENANCE_KEY)


def chunk_files(out: Path) -> dict[int, Path]:
    """{chunk number: path} of the chunk files in `out`/chunks."""
    found = {}
    for p in sorted((Path(out) / "chunks").glob("chunk_*.npz")):
        stem = p.stem[len("chunk_") :]
        if stem.isdigit():
            found[int(stem)] = p
    return found


def scan_chunks(out: Path, sweep: Sweep, size: int | None, log=print) -> tuple[int | None, dict]:
    """(chunk size, {chunk number: run id}) of the trusted chunks of the store `out`.

    A chunk is trusted on its own provenance alone: its checksum holds, and it names this sweep
    file's hash, this code's hash, its own position and the chunk size (the size the sound
    chunks agree on, whatever meta.json's `size` says; else `size`). A damaged or misplaced
    chunk is set aside (`rcm_jax.apps.files.set_aside`) to be recomputed; a sound chunk of
    another sweep file or other code refuses the whole store (ForeignStoreError)."""
    this_code = code_hash()
    sound: dict[int, dict] = {}
    for i, path in chunk_files(out).items():
        try:
            arrays, prov = read_chunk(path)
        except files.DamagedFileError as err:
            files.set_aside(path, str(err), log=log)
            continue
        if prov.get("sweep_hash") != sweep.digest or prov.get("code_hash") != this_code:
            which = (
                f"sweep file hash {prov.get('sweep_hash')}, this file {sweep.digest}"
                if prov.get("sweep_hash") != sweep.digest
                else f"code hash {prov.get('code_hash')}, this code {this_code}"
            )
            raise ForeignStoreError(
                f"{path}: holds results of another sweep file or other rcm_jax code ({which}); "
                "use another --out or remove the directory"
            )
        sound[i] = dict(prov, _arrays=arrays, _path=path)
    sizes = sorted({p.get("chunk_size") for p in sound.values()}, key=str)
    agreed = sizes[0] if len(sizes) == 1 and isinstance(sizes[0], int) else None
    if agreed is not None and size is not None and agreed != size:
        log(
            f"{out}: meta.json says chunk = {size}, its {len(sound)} sound chunks say "
            f"{agreed}: the chunks are trusted and meta.json is rebuilt"
        )
        size = agreed
    if size is None and sound:
        size = agreed
        if size is None:
            raise ForeignStoreError(
                f"{out}: its chunks disagree on the chunk size ({sizes}) and meta.json is gone; "
                "use another --out or remove the directory"
            )
    trusted = {}
    for i, prov in sound.items():
        want = np.arange(i * size, min(sweep.n_members, (i + 1) * size))
        index = prov["_arrays"].get("index")
        if (
            prov.get("chunk") != i
            or prov.get("chunk_size") != size
            or prov.get("n_members") != sweep.n_members
            or index is None
            or not np.array_equal(index, want)
        ):
            reason = (
                f"misplaced (it holds chunk {prov.get('chunk')} of size {prov.get('chunk_size')}, "
                f"expected chunk {i} of size {size})"
            )
            files.set_aside(prov["_path"], reason, log=log)
            continue
        trusted[i] = prov.get("run")
    return size, trusted


def set_aside_stale(out: Path, sweep: Sweep, trusted: dict, n_chunks: int, log=print) -> None:
    """Set aside the derived files that no trusted chunk backs: arrays.npz of an incomplete
    store, members.csv of a store without chunks, a gains.toml this sweep does not use (a folder
    reused after its chunks were removed by hand)."""
    stale = {
        "arrays.npz": len(trusted) < n_chunks,
        "members.csv": not trusted,
        "gains.toml": sweep.gains_text is None,
    }
    for path in (Path(out) / name for name, is_stale in stale.items() if is_stale):
        if path.exists() or path.is_symlink():
            files.set_aside(path, "not backed by the store's chunks", then="it is rebuilt", log=log)


def rebuilt_meta(meta: dict | None, sweep: Sweep, size: int, n_chunks: int, trusted: dict) -> dict:
    """meta.json rebuilt from the chunks: progress (`done_chunks`, `complete`, each run's
    `chunks_done`) recounted from the trusted chunks' provenance; the record of earlier runs
    kept from `meta` where it was readable."""
    if meta is None:  # a new store's (its runs are appended by each call of `run_sweep`)
        out = dict(sweep=sweep.name, sweep_hash=sweep.digest, code_hash=code_hash())
        out.update(seed=sweep.seed, n_members=sweep.n_members, chunk=size, n_chunks=n_chunks)
        out.update(varied=[a.field for a in sweep.axes], created=now(), runs=[], rebuilt=now())
    else:
        out = dict(meta)
    out.update(chunk=size, n_chunks=n_chunks)  # the chunks' own word, not meta.json's
    out["done_chunks"] = sorted(trusted)
    out["complete"] = len(trusted) == n_chunks
    counts = Counter(trusted.values())
    for run in out.get("runs", []):
        if "id" in run:
            run["chunks_done"] = counts.get(run["id"], 0)
    return out


def chunk_arrays(index, seeds, metrics, traces: dict, trace_t) -> dict:
    """The arrays of one chunk file: index (M,), seed (M,), metric_<name> (M, ...) of the
    Metrics `metrics`, trace_<name> (M, T, ...) of `traces`, trace_t (T,) s float64."""
    arrays = {"index": np.asarray(index), "seed": seeds}
    arrays |= {f"metric_{k}": v for k, v in metrics._asdict().items()}
    arrays |= {f"trace_{k}": v for k, v in traces.items()}
    arrays["trace_t"] = np.asarray(trace_t).astype(np.float64)
    return arrays


def load_chunks(out: Path, chunks) -> list[dict]:
    """The arrays of the chunk files `chunks` (numbers) of `out`, each checked again."""
    loaded = []
    for i in sorted(chunks):
        path = chunk_path(out, i)
        try:
            arrays, _ = read_chunk(path)
        except files.DamagedFileError as err:
            raise ValueError(f"{path}: {err}; run the sweep again to recompute it") from None
        loaded.append(arrays)
    return loaded


def _bounds(sweep: Sweep, i: int) -> schema.Safety:
    """The `[safety]` bounds of member `i` (host floats): the base's, or the varied value."""
    pt = points(sweep)[i]
    table = sweep.base.get("safety", {})
    return schema.Safety(
        **{
            k: float(pt.get(f"safety.{k}", table.get(k, schema.field(f"safety.{k}").default)))
            for k in schema.Safety._fields
        }
    )


def summary_note(out: Path, chunks, sweep: Sweep) -> str:
    """What a reader of members.csv must know about the members of `chunks` (numbers): how many
    are lost and why (`rcm_jax.loop.safety`: the first lost member's numbers, its bounds those
    of the sweep's base scenario unless varied), and which metrics have no data (NaN: an empty
    window) in how many others; "" if nothing."""
    loaded = load_chunks(out, chunks)
    diverged = np.concatenate([c["metric_diverged"] for c in loaded]).astype(bool)
    values = {k: np.concatenate([c[f"metric_{k}"] for c in loaded]) for k in METRIC_FIELDS}
    index = np.concatenate([c["index"] for c in loaded])
    parts = []
    reasons = values["lost_reasons"]
    if reasons.any():  # members in index order; the first lost one's bounds (the line quotes)
        order = np.argsort(index)
        values, index = {k: v[order] for k, v in values.items()}, index[order]
        bounds = _bounds(sweep, int(index[np.flatnonzero(values["lost_reasons"])[0]]))
        line = safety.batch_lost_line(values, bounds, index)
        parts.append(line.replace("; member ", "; the first, member ", 1))
    for name in ("rcm_error_rms", "estimation_rms"):
        values = np.concatenate([c[f"metric_{name}"] for c in loaded])
        empty = int(np.sum(np.isnan(values) & ~diverged))
        if empty:
            parts.append(f"{name} has no data (NaN, an empty window) in {empty} members")
    return "; ".join(parts)


def format_value(v) -> str:
    """A varied value as members.csv writes it (a vector joined by ';', floats by repr)."""
    if isinstance(v, list):
        return ";".join(format_value(x) for x in v)
    if isinstance(v, float):
        return repr(v)
    return str(v)


def table_header(sweep: Sweep) -> list[str]:
    """The columns of members.csv."""
    return ["index", *(a.field for a in sweep.axes), "seed", *metric_columns()]


def chunk_rows(sweep: Sweep, arrays: dict, pts: list[dict]) -> list[tuple[int, list[str]]]:
    """(index, row) of members.csv for each member of one chunk's `arrays`."""
    rows = []
    for j, i in enumerate(arrays["index"]):
        i = int(i)
        row = [str(i), *(format_value(pts[i][a.field]) for a in sweep.axes)]
        row.append(str(int(arrays["seed"][j])))
        for f in METRIC_FIELDS:
            v = arrays[f"metric_{f}"][j]
            if f == "estimation_rms_axis_rel":
                row += [repr(float(x)) for x in v]
            elif f in ("diverged", "lost"):
                row.append(str(bool(v)).lower())
            elif f == "lost_reasons":
                row.append(str(int(v)))
            else:
                row.append(repr(float(v)))
        rows.append((i, row))
    return rows


def write_table(sweep: Sweep, out: Path, chunks, rows: dict | None = None):
    """members.csv from the completed chunks (numbers): one row per member, sorted by index.
    `rows` ({chunk: `chunk_rows`}) caches the rows of chunks already read, so that a run
    rewriting the table after every chunk reads each chunk once; missing ones are read."""
    rows = {} if rows is None else rows
    pts = None
    for i in sorted(chunks):
        if i not in rows:
            pts = pts if pts is not None else points(sweep)
            rows[i] = chunk_rows(sweep, load_chunks(out, [i])[0], pts)
    ordered = sorted((r for i in chunks for r in rows[i]), key=lambda r: r[0])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(table_header(sweep))
    w.writerows(r for _, r in ordered)
    files.atomic_write(out / "members.csv", buf.getvalue().encode())


def write_arrays(out: Path, chunks):
    """arrays.npz: the traces of every member of the chunks (numbers), in index order."""
    chunks = load_chunks(out, chunks)
    index = np.concatenate([c["index"] for c in chunks])
    order = np.argsort(index)
    arrays = {"index": index[order], "t": chunks[0]["trace_t"]}
    for k in [k for k in chunks[0] if k.startswith("trace_") and k != "trace_t"]:
        arrays[k[len("trace_") :]] = np.concatenate([c[k] for c in chunks])[order]
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    files.atomic_write(out / "arrays.npz", buf.getvalue())


def read_table(path: str | Path) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of a members.csv, every cell a string (([], []) when empty)."""
    r = list(csv.reader(io.StringIO(read_text(path, max_bytes=None), newline="")))
    return (r[0], r[1:]) if r else ([], [])


def store_sweep(out: str | Path) -> Sweep:
    """The sweep a result directory was made from (its saved sweep.toml); errors name the file."""
    out = Path(out)
    if not out.is_dir():
        raise InputError(f"{out}: not a folder; expected a sweep's result directory")
    if not (out / "sweep.toml").exists() or not (out / "meta.json").exists():
        raise FileNotFoundError(f"{out}: not a sweep result directory (no sweep.toml/meta.json)")
    try:
        meta = json.loads(read_text(out / "meta.json", max_bytes=None))
        if not isinstance(meta, dict) or not isinstance(meta.get("sweep"), str):
            raise ValueError("no sweep name")
    except (ValueError, RecursionError) as err:
        raise InputError(
            f"{out / 'meta.json'}: damaged ({err}); run the sweep again to rebuild it"
        ) from None
    gains = out / "gains.toml"
    return load_sweep(
        out / "sweep.toml",
        name=meta["sweep"],
        gains=gains if gains.exists() else None,
        limits=NO_LIMITS,  # it ran (perhaps with raised limits): reading it allocates nothing
    )

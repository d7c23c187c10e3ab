"""Result files: written atomically (`atomic_write`, `write_csv`), their folder checked before
any computation (`check_output_dir`) and locked while in use (`store_lock`), a damaged file set
aside (`set_aside`), and NPZ files with a JSON document and a checksum (`save_checked_npz`,
`load_checked_npz`); the lines of a markdown table (`markdown_table`)."""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import socket
import stat
import sys
import tempfile
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np

from rcm_jax.loop.inputs import InputError


class StoreBusyError(ValueError):
    """Another process holds the result folder's lock."""


class DamagedFileError(Exception):
    """A result file that cannot be trusted: unreadable or truncated, without its document or
    checksum, or with contents that do not match the checksum."""


def atomic_write(path: str | Path, data: bytes | str) -> Path:
    """Write `data` to `path` through a temporary file in the same folder, flushed to disk and
    renamed over `path` (atomic on POSIX): an interrupted write leaves the old file or none,
    never a truncated one. Creates the parent folder. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def write_csv(path: str | Path, rows: list[dict], fields: list[str] | None = None) -> Path:
    """`rows` as a CSV file (atomically), under a header of `fields` (default: the first row's
    keys)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fields if fields is not None else list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    return atomic_write(path, buf.getvalue())


def markdown_table(rows: list[dict], fmt=str) -> list[str]:
    """The lines of a markdown table of `rows` (the first row's keys as the header), each cell
    `fmt(value)`."""
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    return lines + ["| " + " | ".join(fmt(r[k]) for k in keys) + " |" for r in rows]


def check_output_dir(path: str | Path | None, option: str = "--out") -> Path:
    """`path` as a Path if it can be a command's output folder: a non-empty name that is an
    existing writable folder, or one that can be created (no file along the way, the first
    existing ancestor a writable folder in which a folder can be made: tried with a temporary
    one, removed at once, since permission bits do not tell, e.g. under /proc); else an
    `InputError` naming `option` and the path. Leaves nothing behind."""
    if path is None or str(path).strip() == "":
        raise InputError(f"{option}: expected a folder name, got an empty string")
    p = probe = Path(path)
    where = f"{option} {p}"
    while True:
        try:
            is_dir = probe.is_dir()
            exists = probe.exists() or probe.is_symlink()
        except OSError as err:  # a symlink loop, a name too long
            raise InputError(f"{where}: cannot be used ({err.strerror or err})") from None
        if exists and not is_dir:
            what = "is a file" if probe == p else f"lies below the file {probe}"
            raise InputError(f"{where}: {what}; expected a folder")
        if exists or probe.parent == probe:
            break
        probe = probe.parent
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"{where}: {probe} is not writable")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".rcm_jax_probe.", dir=probe))
    except OSError as err:
        raise InputError(
            f"{where}: cannot make a folder in {probe} ({err.strerror or err})"
        ) from None
    return p


def set_aside(path: Path, reason: str, then: str = "it will be recomputed", log=print) -> Path:
    """Move the damaged file `path` to `<folder>/damaged/<name>.<time>` (kept, never deleted)
    and log one line naming it, the reason and what happens next (`then`). Returns the new
    path."""
    dest_dir = path.parent / "damaged"
    dest_dir.mkdir(exist_ok=True)
    stem = f"{path.name}.{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"
    dest, n = dest_dir / stem, 1
    while dest.exists() or dest.is_symlink():  # never over an earlier copy
        dest, n = dest_dir / f"{stem}-{n}", n + 1
    os.replace(path, dest)
    log(f"{path}: {reason}; set aside as {dest}, {then}")
    return dest


@contextlib.contextmanager
def store_lock(folder: str | Path, what: str = "result folder"):
    """Hold an exclusive lock on `folder` (created if missing) for the block; `StoreBusyError`
    naming the holder (pid, host, start, command) if another process holds it."""
    import fcntl

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / ".lock"
    with open(path, "a+") as fh:  # closing the descriptor releases the lock
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            try:
                holder = json.loads(fh.read() or "{}")
            except ValueError:
                holder = {}
            who = (
                f"pid {holder.get('pid', '?')} on {holder.get('host', '?')} since "
                f"{holder.get('since', '?')} ({holder.get('command', '?')})"
            )
            raise StoreBusyError(
                f"{folder}: this {what} is in use by {who}; wait for it to finish, or stop it"
            ) from None
        fh.seek(0)
        fh.truncate()
        holder = dict(pid=os.getpid(), host=socket.gethostname())
        holder["since"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        holder["command"] = " ".join(["rcm-jax", *sys.argv[1:]])[:200]
        fh.write(json.dumps(holder))
        fh.flush()
        yield path


@contextlib.contextmanager
def shared_lock(folder: str | Path, what: str = "result folder", first: bool = False):
    """Hold a shared lock on `folder`/.lock-workers for the block: every process of one run
    (one, or a group of several, `rcm_jax.apps.cluster`) holds it while it computes.

    With `first` (process 0, which holds `store_lock` already) the lock is taken exclusively
    once, to make sure that no process of an earlier run is still at work in `folder` (its
    process 0 may have died and left it running; `StoreBusyError` says so), then shared. The
    others take it after process 0 has, and never exclusively."""
    import fcntl

    path = Path(folder) / ".lock-workers"
    with open(path, "a+") as fh:
        if first:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise StoreBusyError(
                    f"{folder}: a process of an earlier run is still at work in this {what} "
                    "(a member of a process group whose process 0 has ended); wait for it to "
                    "finish, or stop it"
                ) from None
        fcntl.flock(fh.fileno(), fcntl.LOCK_SH)
        yield path


@contextlib.contextmanager
def brief_lock(folder: str | Path):
    """Hold `folder`/.lock-table exclusively for the block, waiting for it: the processes of one
    run take turns at the files they share (a sweep's members.csv, meta.json, arrays.npz)."""
    import fcntl

    with open(Path(folder) / ".lock-table", "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        yield


def digest_arrays(arrays: dict, extra: bytes = b"") -> str:
    """sha256 (hex) of `extra` and the named arrays (names, dtypes, shapes and bytes, in name
    order): equal for equal content, whatever the file's compression."""
    h = hashlib.sha256(extra)
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


CHECKSUM_KEY = "__checksum__"


def is_regular_file(path: str | Path) -> bool:
    """Whether `path` is (or links to) a regular file: never True for a FIFO or a device,
    which would block or never end when read."""
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return False


def save_checked_npz(path: str | Path, arrays: dict, doc: dict, key: str) -> None:
    """`arrays` to `path` (atomically, uncompressed NPZ), with the JSON `doc` as the uint8
    array `key` and `__checksum__`, the sha256 of the arrays and the document."""
    meta = json.dumps(doc, sort_keys=True).encode()
    checksum = digest_arrays(arrays, meta).encode()
    buf = io.BytesIO()
    documents = {
        key: np.frombuffer(meta, np.uint8),
        CHECKSUM_KEY: np.frombuffer(checksum, np.uint8),
    }
    np.savez(buf, **arrays, **documents)
    atomic_write(path, buf.getvalue())


def load_checked_npz(path: str | Path, key: str) -> tuple[dict, dict]:
    """(arrays, document) of a file written by `save_checked_npz` with the same `key`, loaded
    without pickle; `DamagedFileError` saying why it cannot be trusted."""
    if not is_regular_file(path):
        raise DamagedFileError("not a regular file (a folder, device, FIFO or broken link)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error) as err:
        raise DamagedFileError(f"unreadable ({type(err).__name__}: {err})") from None
    meta = arrays.pop(key, None)
    checksum = arrays.pop(CHECKSUM_KEY, None)
    if meta is None or checksum is None:
        raise DamagedFileError(f"no {key.strip('_')} or checksum (written by an older rcm_jax)")
    if digest_arrays(arrays, meta.tobytes()) != checksum.tobytes().decode(errors="replace"):
        raise DamagedFileError("checksum mismatch: its contents were changed or damaged")
    try:
        doc = json.loads(meta.tobytes())
    except (ValueError, RecursionError):
        raise DamagedFileError(f"its {key} is not JSON") from None
    if not isinstance(doc, dict):
        raise DamagedFileError(f"its {key} is not a table")
    return arrays, doc

"""A folder of compiled rollout programs, so that a second process skips tracing them too.

JAX's persistent compilation cache (`rcm_jax.enable_compilation_cache`) stores what XLA
compiled, but a fresh process still traces and lowers the rollout before it can ask the cache:
for a short `rcm-jax simulate` that is most of what the second run spends
(`results/bench/warm_start_cpu.md`). This module keeps the compiled executable itself
(`jax.experimental.serialize_executable`) of each top-level call of an `rcm_jax.loop.sim.compiled`
program of a module-level function (a closure's captured values would not be in the key), under
a key of everything that decides the program: the function, the values of its
static arguments, the tree structure (with the scenario's static options) and the shape, dtype
and weak type of every other argument, the digest of rcm_jax's own source files, the versions of
JAX and jaxlib, the devices, the XLA options and flags and the JAX settings that change what is
traced (x64, matmul precision, random number implementation). A file that is missing, damaged
or from another build is compiled anew and written again (atomically); it never gives a result
other than the one compiling would. Off unless `use(folder)` turned it on
(`rcm_jax.enable_compilation_cache` does, for `<cache folder>/executables`).
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import os
import pickle
import tempfile
from pathlib import Path

import jax

_FOLDER: Path | None = None
_LOADED: dict[str, object] = {}  # key -> executable, for this process


def use(folder: str | os.PathLike | None) -> None:
    """Store and read compiled programs in `folder` (None: off)."""
    global _FOLDER
    _FOLDER = None if folder is None else Path(folder)
    _LOADED.clear()


def folder() -> Path | None:
    """The folder in use, or None."""
    return _FOLDER


@functools.cache
def _source_digest() -> str:
    """sha256 of rcm_jax's source and data files (names and contents): a change of the code or
    of the robot's tables is a change of the key."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    files = [*root.rglob("*.py"), *root.glob("data/*.toml"), *root.glob("data/*.xml")]
    for path in sorted(files):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _settings() -> tuple:
    from importlib.metadata import version

    cfg = jax.config
    return (
        _source_digest(),
        jax.__version__,
        version("jaxlib"),
        tuple(f"{d.platform}:{d.device_kind}:{d.id}" for d in jax.devices()),
        os.environ.get("XLA_FLAGS", ""),
        cfg.jax_enable_x64,
        str(cfg.jax_default_matmul_precision),
        cfg.jax_default_prng_impl,
        cfg.jax_threefry_partitionable,
    )


def _static_positions(fn, jit_kwargs: dict) -> set[int]:
    nums = jit_kwargs.get("static_argnums", ())
    nums = {nums} if isinstance(nums, int) else set(nums)
    names = jit_kwargs.get("static_argnames", ())
    names = {names} if isinstance(names, str) else set(names)
    params = list(inspect.signature(fn).parameters)
    return nums | {params.index(n) for n in names if n in params}


def call(fn, top, jit_kwargs: dict, options, args: tuple):
    """`top(*args)` (a top-level `jax.jit` of `fn` with `jit_kwargs` and compiler `options`),
    through the folder's executable for these arguments when there is one, else compiled and
    stored. Positional arguments only (the callers' form); anything unusual goes to `top`."""
    statics = _static_positions(fn, jit_kwargs)
    dynamic = tuple(a for i, a in enumerate(args) if i not in statics)
    leaves, tree = jax.tree_util.tree_flatten((dynamic, {}))
    try:  # pickled, not repr'd: a repr may abridge an array of the tree's static data
        avals = tuple((t.shape, str(t.dtype), t.weak_type) for t in (jax.typeof(x) for x in leaves))
        fixed = tuple(a for i, a in enumerate(args) if i in statics)
        what = pickle.dumps((fixed, tree, avals, options))
    except Exception:
        return top(*args)
    h = hashlib.sha256(what)
    h.update(repr((fn.__module__, fn.__qualname__, _settings())).encode())
    key = h.hexdigest()[:40]
    exe = _LOADED.get(key) or _load(key)
    if exe is None:
        exe = _compile(top, args)
        _save(key, exe)
    _LOADED[key] = exe
    return exe(*dynamic)


def _compile(top, args):
    """`top` compiled for `args` by XLA itself, never read from JAX's persistent compilation
    cache: an executable that the cache loaded serializes without parts of its code on the CPU
    (jaxlib 0.10: a later process that loads it fails with "Function ... not found"), and the
    cache holds the program whenever this folder's key changed but the program did not (an
    edit of rcm_jax's source, another static argument of the same program)."""
    enabled = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        return top.lower(*args).compile()
    finally:
        jax.config.update("jax_enable_compilation_cache", enabled)


def _load(key: str):
    path = _FOLDER / f"{key}.exe"
    if not path.is_file():
        return None
    from jax.experimental import serialize_executable

    try:
        payload, in_tree, out_tree = pickle.loads(path.read_bytes())
        return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    except Exception:  # damaged or from another build: compile anew
        return None


def _save(key: str, exe) -> None:
    from jax.experimental import serialize_executable

    try:
        data = pickle.dumps(serialize_executable.serialize(exe))
        _FOLDER.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=_FOLDER, suffix=".part")
    except Exception:  # a read-only folder, a backend that cannot serialize: just run
        return
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, _FOLDER / f"{key}.exe")
    except OSError:
        Path(tmp).unlink(missing_ok=True)

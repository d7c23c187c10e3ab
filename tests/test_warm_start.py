"""Warm starts: JAX's persistent compilation cache and the folder of stored executables
(`rcm_jax.loop.executables`), which the CLI turns on (`rcm_jax.enable_compilation_cache`).
Oracles: JAX's own configuration in a fresh interpreter; the cache folder's entries, JAX's log of
what it traced and compiled, and the files written, after a first and a second `rcm-jax
simulate`; the program compiled without the store, for the stored executable's results."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from rcm_jax.loop import executables, sim

CONFIGURED = """
import json, rcm_jax, jax
path = rcm_jax.enable_compilation_cache()
print(json.dumps([path, jax.config.jax_compilation_cache_dir]))
"""


def _fresh(code: str, env: dict) -> list:
    base = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION", "RCM_JAX"))}
    out = subprocess.run(
        [sys.executable, "-c", code], env={**base, **env}, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.splitlines()[-1])


def test_the_cache_goes_to_the_users_folder_unless_told_otherwise(tmp_path):
    home = tmp_path / "home"
    default = str(home / ".cache" / "rcm_jax" / "jax")
    assert _fresh(CONFIGURED, {"HOME": str(home)}) == [default, default]
    assert Path(default).is_dir()
    mine = str(tmp_path / "mine")
    assert _fresh(CONFIGURED, {"HOME": str(home), "RCM_JAX_CACHE_DIR": mine}) == [mine, mine]
    xdg = tmp_path / "xdg"
    want = str(xdg / "rcm_jax" / "jax")
    assert _fresh(CONFIGURED, {"HOME": str(home), "XDG_CACHE_HOME": str(xdg)}) == [want, want]
    # switched off, or a cache of the user's own: nothing changes
    assert _fresh(CONFIGURED, {"HOME": str(home), "RCM_JAX_NO_CACHE": "1"}) == [None, None]
    theirs = str(tmp_path / "theirs")
    env = {"HOME": str(home), "JAX_COMPILATION_CACHE_DIR": theirs}
    assert _fresh(CONFIGURED, env) == [None, theirs]


TINY = """[task]
q0 = [0.0, 0.5, 0.0, -1.0, 0.0, 1.0, 0.0]
[timing]
duration = 0.02
settle_time = 0.0
"""


def _entries(folder: Path) -> set[str]:
    return {p.name for p in folder.rglob("*") if p.is_file()} if folder.exists() else set()


OFF = {"RCM_JAX_NO_CACHE": "1"}


@pytest.mark.parametrize("switch", [None, "off"])
def test_a_second_simulate_reads_the_programs_the_first_compiled(tmp_path, switch):
    """switch None: the cache on (the default); "off": the first run with the flag
    `--no-cache`, the second with `RCM_JAX_NO_CACHE=1` (each switch alone must leave the cache
    folder empty, and the second run compiles as much as the first)."""
    scenario = tmp_path / "tiny.toml"
    scenario.write_text(TINY)
    cache = tmp_path / "cache"
    base = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION", "RCM_JAX"))}
    env = {**base, "RCM_JAX_CACHE_DIR": str(cache), "JAX_PLATFORMS": "cpu", "JAX_LOG_COMPILES": "1"}
    argv = [sys.executable, "-m", "rcm_jax"]
    runs = []
    switches = [([], {})] * 2 if switch is None else [(["--no-cache"], {}), ([], OFF)]
    for k, (flag, k_env) in enumerate(switches):
        cmd = [*argv, *flag, "simulate", str(scenario), "--out", str(tmp_path / f"out{k}")]
        out = subprocess.run(cmd, env={**env, **k_env}, capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-2000:]
        runs.append((_entries(cache), out.stderr.count("Compiling ")))
    first, second = (np.load(tmp_path / f"out{k}" / "trajectory.npz") for k in range(2))
    for name in first.files:  # the stored executable gives the compiled program's trajectory
        np.testing.assert_array_equal(first[name], second[name], err_msg=name)
    assert (tmp_path / "out0" / "metrics.json").read_text() == (
        tmp_path / "out1" / "metrics.json"
    ).read_text()
    (entries0, compiled0), (entries1, compiled1) = runs
    assert compiled0 > 0
    if switch is None:
        assert any(e.endswith(".exe") for e in entries0), "the first run stored no executable"
        assert entries1 == entries0, "the second run compiled a program the first had stored"
        assert compiled1 == 0, "the second run traced and compiled programs again"
    else:
        assert not entries0 and not entries1
        assert compiled1 == compiled0


TRACES = []


def _scaled(x, n, flag):
    TRACES.append(n)  # runs once per trace
    return {"y": x * n + (1.0 if flag else 0.0), "s": jnp.sum(x)}


_scaled_jit = sim.compiled(_scaled, xla=False, static_argnums=(1, 2))


def test_stored_executables_are_keyed_on_statics_and_shapes_and_survive_damage(
    tmp_path, monkeypatch
):
    loads = []  # per look-up of the folder: whether a stored executable was read
    load = executables._load
    monkeypatch.setattr(executables, "_load", lambda key: loads.append(load(key)) or loads[-1])
    x = jnp.arange(4.0)
    want = np.arange(4.0) * 3 + 1.0

    def check(out):
        np.testing.assert_array_equal(out["y"], want)
        assert float(out["s"]) == 6.0

    executables.use(tmp_path)
    try:
        check(_scaled_jit(x, 3, True))
        assert TRACES == [3] and loads == [None] and len(list(tmp_path.glob("*.exe"))) == 1
        check(_scaled_jit(x, 3, True))  # in memory: the folder is not read again
        assert len(loads) == 1
        executables.use(tmp_path)  # as a fresh process: nothing loaded in memory
        check(_scaled_jit(x, 3, True))
        assert len(loads) == 2 and loads[-1] is not None, "the stored executable was not read"
        _scaled_jit(x, 3, False)  # another static value
        _scaled_jit(jnp.arange(5.0), 3, True)  # another shape
        assert loads[2:] == [None, None] and len(list(tmp_path.glob("*.exe"))) == 3
        for f in tmp_path.glob("*.exe"):  # damaged files: compiled anew and rewritten
            f.write_bytes(b"not an executable")
        executables.use(tmp_path)
        check(_scaled_jit(x, 3, True))
        assert loads[-1] is None
        executables.use(tmp_path)
        check(_scaled_jit(x, 3, True))
        assert loads[-1] is not None, "the rewritten file was not read"
        assert not list(tmp_path.glob("*.part"))
    finally:
        executables.use(None)
    _scaled_jit(jnp.arange(6.0), 3, True)  # off: the plain jit, nothing read or written
    assert len(loads) == 6 and len(list(tmp_path.glob("*.exe"))) == 3


def test_a_program_in_jaxs_cache_but_not_in_the_folder_is_stored_so_that_it_loads(tmp_path):
    """JAX's persistent cache holds the rollout but the folder does not (here: a first run with
    a JAX cache of the user's own in the same folder; in use: an edit of rcm_jax's source changes
    the folder's key, not the program). The run that stores it in the folder, and the next run
    that loads it from there, give the first run's trajectory. An executable that JAX's cache
    had loaded, stored as it was, failed to run in the next process ("Function ... not found",
    jaxlib 0.10, CPU)."""
    scenario = tmp_path / "tiny.toml"
    scenario.write_text(TINY)
    cache = tmp_path / "cache"
    base = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION", "RCM_JAX"))}
    base["JAX_PLATFORMS"] = "cpu"
    for k in range(3):
        if k == 0:  # JAX's cache alone (the user's own: rcm_jax leaves it as it is)
            env = {**base, "JAX_COMPILATION_CACHE_DIR": str(cache)}
        else:
            env = {**base, "RCM_JAX_CACHE_DIR": str(cache)}
        cmd = [sys.executable, "-m", "rcm_jax", "simulate", str(scenario)]
        cmd += ["--out", str(tmp_path / f"out{k}")]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, (k, out.stderr[-2000:])
        if k == 0:
            assert any(p.name.endswith("-cache") for p in cache.iterdir()), "JAX's cache is empty"
            assert not (cache / "executables").exists()
    assert list((cache / "executables").glob("*.exe"))
    first, last = (np.load(tmp_path / f"out{k}" / "trajectory.npz") for k in (0, 2))
    for name in first.files:
        np.testing.assert_array_equal(first[name], last[name], err_msg=name)

"""The built wheel works outside the source tree, as a user who depends on rcm_jax installs it.

The wheel is built from a copy of the package's own files (pyproject, README, rcm_jax/), installed
without dependencies into a temporary target that comes before this environment's packages on
`PYTHONPATH`, and used from a temporary working directory that holds nothing of the checkout
but a scenario file: the README's closed-loop example and `rcm-jax simulate` must run there.
Before the MJCF travelled as package data, both failed with "mjcf/lwr4plus.xml not found".
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "sweeps" / "scenarios" / "breathing_contact.toml"


def _run(args, cwd, env, timeout=600):
    done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, (
        f"{args[:4]} exited {done.returncode}:\n{done.stdout}\n{done.stderr}"
    )
    return done


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(site folder holding the installed wheel, the wheel's path, environment to run in)."""
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    shutil.copytree(
        REPO / "rcm_jax", src / "rcm_jax", ignore=shutil.ignore_patterns("__pycache__", "*.pyc")
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(PIP_DISABLE_PIP_VERSION_CHECK="1", PIP_NO_INPUT="1")
    pip = [sys.executable, "-m", "pip"]
    _run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(root / "dist"), str(src)],
        root,
        env,
    )
    (wheel,) = (root / "dist").glob("rcm_jax-*.whl")
    site = root / "site"
    _run(
        [*pip, "install", "--no-deps", "--no-compile", "--target", str(site), str(wheel)], root, env
    )
    env.update(PYTHONPATH=str(site), JAX_PLATFORMS="cpu")
    return site, wheel, env


@pytest.fixture
def elsewhere(tmp_path):
    """A working directory outside the checkout, with nothing of it."""
    work = tmp_path / "user"
    work.mkdir()
    return work


def test_wheel_carries_the_package_data(installed):
    _, wheel, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    for data in ("rcm_jax/data/lwr4plus.toml", "rcm_jax/data/lwr4plus.xml"):
        assert data in names
    assert not any(n.startswith(("mjcf/", "tests/", "results/")) for n in names)
    packaged = zipfile.ZipFile(wheel).read("rcm_jax/data/lwr4plus.xml")
    assert packaged == (REPO / "mjcf" / "lwr4plus.xml").read_bytes()


def test_readme_closed_loop_example_runs_from_the_installed_wheel(installed, elsewhere):
    site, _, env = installed
    blocks = re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), flags=re.S)
    (tour,) = [b for b in blocks if "simulate_batch" in b]
    script = (
        "import rcm_jax, pathlib\n"
        f"assert pathlib.Path(rcm_jax.__file__).is_relative_to({str(site)!r}), rcm_jax.__file__\n"
        + tour
        + "\nprint('SHAPE', tuple(traj.f_hat.shape), 'ERRORS', *map(float, m.estimation_rms_rel))\n"
    )
    out = _run([sys.executable, "-c", script], elsewhere, env).stdout
    shape, errors = re.search(r"SHAPE (.*) ERRORS (.*)", out).groups()
    assert shape == "(3, 200, 3)"
    err = [float(e) for e in errors.split()]
    assert len(err) == 3 and err[0] > err[1] > err[2] > 0  # faster observers track better
    assert not list(elsewhere.iterdir())  # nothing written into the user's folder


@pytest.mark.float32
def test_rcm_jax_simulate_runs_from_the_installed_wheel(installed, elsewhere):
    site, _, env = installed
    script = site / "bin" / "rcm-jax"
    assert script.is_file(), "the wheel's console script"
    (elsewhere / "scenarios").mkdir()
    shutil.copy2(SCENARIO, elsewhere / "scenarios" / SCENARIO.name)
    done = _run(
        [sys.executable, str(script), "simulate", f"scenarios/{SCENARIO.name}", "--out", "out"],
        elsewhere,
        env,
    )
    out = elsewhere / "out"
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "trajectory.npz"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert not metrics["diverged"]
    assert 0 < metrics["rcm_error_rms"] < 0.01  # m: the RCM held under contact and breathing
    assert "wrote out/trajectory.npz and metrics.json" in done.stdout
    assert sorted(p.name for p in elsewhere.iterdir()) == ["out", "scenarios"]

"""Where a result came from: code digest, git revision, package versions, device.

Result stores (sweeps, tuning checkpoints) record these and refuse to resume with different
code: resuming would otherwise mix numbers from two versions of the simulation in one table.
"""

from __future__ import annotations

import functools
import hashlib
import platform
import subprocess
from pathlib import Path

_PKG = Path(__file__).resolve().parents[1]


# the modules whose code decides the numbers in a sweep table or a tuning run (not the CLI,
# plots, benchmarks or progress output, whose edits change no result)
NUMERIC_MODULES = (
    "core/params",
    "core/kinematics",
    "core/dynamics",
    "core/rcm",
    "loop/kinematic_sim",
    "core/identification",
    "loop/mjcf",
    "core/observer",
    "core/profiles",
    "loop/scenario",
    "loop/sim",
    "loop/metrics",
    "apps/tuning/loss",
    "apps/tuning/run",
    "apps/sweep/run",
)


@functools.cache
def code_digest() -> str:
    """sha256 (16 hex digits) of rcm_jax's numerical modules, its data files and the MJCF."""
    h = hashlib.sha256()
    files = [_PKG / f"{m}.py" for m in NUMERIC_MODULES] + sorted((_PKG / "data").glob("*.toml"))
    mjcf = _PKG.parent / "mjcf" / "lwr4plus.xml"
    if mjcf.exists():
        files.append(mjcf)
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def git_revision() -> str:
    """`git rev-parse HEAD` of the checkout rcm_jax runs from, with '+dirty' for local edits;
    'unknown' outside a git checkout."""
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=_PKG, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        if not rev:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", str(_PKG)],
            cwd=_PKG,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for pkg in ("rcm_jax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "optax", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out

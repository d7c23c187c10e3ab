"""Shared fixtures. Tests run in float64 (x64) unless marked `float32`; the package itself never
switches x64 at import time."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest

import rcm_jax

# MuJoCo C appends its warnings to MUJOCO_LOG.TXT in the working directory unless a handler is
# set; no test may leave one behind (the session fails if one appears or grows).
_MUJOCO_LOGS = {
    Path.cwd() / "MUJOCO_LOG.TXT",
    Path(__file__).resolve().parents[1] / "MUJOCO_LOG.TXT",
}


def _log_sizes() -> dict[Path, int]:
    return {p: p.stat().st_size if p.exists() else -1 for p in _MUJOCO_LOGS}


_LOGS_AT_START = _log_sizes()

# Before any test computes (importing JAX or rcm_jax starts nothing): XLA reads its flags once,
# and without them the MJX rollouts run ~680x slower on this CPU. The CLI makes the same call.
rcm_jax.configure_xla_cpu()

# One persistent compilation cache for the session: the pytest-xdist workers and the
# subprocesses the tests start (the CLI, the installed wheel, the README example) inherit it
# from the environment, so a program that one process compiled is not compiled again in another
# (JAX keys it by the program, the XLA flags and the versions; source locations are not part of
# the key). The process that made it removes it at the end; a cache you set yourself is kept.
_CACHE = "JAX_COMPILATION_CACHE_DIR"
_CACHE_OWNER = "RCM_JAX_TEST_CACHE_OWNER"
if _CACHE not in os.environ:
    os.environ[_CACHE] = tempfile.mkdtemp(prefix="rcm_jax_tests_xla_cache_")
    os.environ[_CACHE_OWNER] = str(os.getpid())
jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE])

# The longest files first, longest first (so that the last files to start are short ones and
# neither worker idles at the end): `make test` hands whole files to its workers
# (--dist loadfile) in this order. Measured item time on the 2-core CPU (seconds, stop 48's
# suite): test_tune ~310, test_bench ~280, test_layouts ~205, test_force_study ~200,
# test_dynamics ~165, test_multi_process ~145, ... Other files follow in their order.
_LONG_FILES = (
    "test_tune.py",
    "test_bench.py",
    "test_layouts.py",
    "test_force_study.py",
    "test_dynamics.py",
    "test_multi_process.py",
    "test_sim_params.py",
    "test_closed_loop.py",
    "test_split.py",
    "test_stability.py",
    "test_trocar.py",
    "test_warm_start.py",
    "test_rcm_force.py",
    "test_kinematic_sim.py",
    "test_scalar_kernels.py",
    "test_scheduled.py",
    "test_runaway.py",
    "test_render.py",
    "test_sweep.py",
    "test_store.py",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(_LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file


def pytest_unconfigure(config):
    if os.environ.get(_CACHE_OWNER) == str(os.getpid()):
        shutil.rmtree(os.environ[_CACHE], ignore_errors=True)


def pytest_sessionfinish(session, exitstatus):
    grown = [str(p) for p, size in _log_sizes().items() if size > _LOGS_AT_START[p]]
    if grown:
        print(f"\nFAILED: the test session wrote MuJoCo's warning log {', '.join(grown)}")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_configure(config):
    config.addinivalue_line("markers", "float32: run this test in JAX's default float32")
    config.addinivalue_line("markers", "slow: longer rollouts (still CPU-friendly)")


@pytest.fixture(autouse=True)
def _precision(request):
    if request.node.get_closest_marker("float32"):
        with jax.enable_x64(False):
            yield
    else:
        with jax.enable_x64(True):
            yield


@pytest.fixture
def params():
    """The thesis's LWR 4+ parameters in the active precision."""
    import rcm_jax

    return rcm_jax.lwr4plus()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def random_states(rng, params, n):
    """n random (q, qd, qdd) inside the joint and velocity limits, float64 NumPy (the bench's
    states, drawn from `rng` within `params`' limits)."""
    from rcm_jax.apps.bench.workload import random_states as draw

    return draw(n, rng, params)


def pinocchio_model(params):
    """Pinocchio chain built from the DH table inside the tests (independent of rcm_jax's FK).

    Joint i is a revolute about z of a joint frame placed at DH frame i-1; link i's inertia is
    moved into that frame through the fixed DH part Tz(d_i) Tx(a_i) Rx(alpha_i).
    """
    import pinocchio as pin

    a, alpha, d = (np.asarray(v, np.float64) for v in (params.a, params.alpha, params.d))
    model = pin.Model()
    parent, placement = 0, np.eye(4)
    for i in range(7):
        jid = model.addJoint(
            parent, pin.JointModelRZ(), pin.SE3(placement[:3, :3], placement[:3, 3]), f"j{i + 1}"
        )
        ca, sa = np.cos(alpha[i]), np.sin(alpha[i])
        F = np.array([[1, 0, 0, a[i]], [0, ca, -sa, 0], [0, sa, ca, d[i]], [0, 0, 0, 1.0]])
        com = F[:3, :3] @ np.asarray(params.com[i], np.float64) + F[:3, 3]
        inertia = F[:3, :3] @ np.asarray(params.inertia[i], np.float64) @ F[:3, :3].T
        body = pin.Inertia(float(params.mass[i]), com, inertia)
        model.appendBodyToJoint(jid, body, pin.SE3.Identity())
        frame_parent = model.addFrame(
            pin.Frame(f"dh{i + 1}", jid, 0, pin.SE3(F[:3, :3], F[:3, 3]), pin.FrameType.OP_FRAME)
        )
        del frame_parent
        parent, placement = jid, F
    model.gravity.linear = np.asarray(params.gravity_base, np.float64)
    model.damping[:] = np.asarray(params.viscous_friction, np.float64)
    return model

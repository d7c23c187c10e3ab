"""Shared fixtures. Tests run in float64 (x64) unless marked `float32`; the package itself never
switches x64 at import time."""

from __future__ import annotations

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
    from rcm_jax.apps.bench.reference.data import random_states as draw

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

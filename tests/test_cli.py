"""`rcm-jax` sets up the process before a command, and runs its float32 matrix products at full
precision.

On a GPU, XLA's default precision runs float32 dots in TF32; on an H100 that moved the bench
rollout 50x further from the float64 reference (results/bench/gpu.md). The CPU ignores the
setting, so these tests read the precision off the lowered program instead of the numbers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

import rcm_jax
from rcm_jax.apps import cli, runtime


def _lowered_dot() -> str:
    a = jnp.ones((3, 3), jnp.float32)
    return jax.jit(jnp.dot).lower(a, a).as_text()


def test_matmul_precision_marks_dots_highest(monkeypatch):
    monkeypatch.delenv("JAX_DEFAULT_MATMUL_PRECISION", raising=False)
    assert "HIGHEST" not in _lowered_dot()
    with runtime.matmul_precision():
        assert "HIGHEST" in _lowered_dot()
    assert "HIGHEST" not in _lowered_dot()  # scoped: restored after the command


def test_use_full_precision_sets_the_process_default(monkeypatch):
    monkeypatch.delenv("JAX_DEFAULT_MATMUL_PRECISION", raising=False)
    before = jax.config.jax_default_matmul_precision
    try:
        assert "HIGHEST" not in _lowered_dot()
        assert rcm_jax.use_full_precision() is True
        assert "HIGHEST" in _lowered_dot()
        monkeypatch.setenv("JAX_DEFAULT_MATMUL_PRECISION", "default")
        jax.config.update("jax_default_matmul_precision", before)
        with pytest.warns(RuntimeWarning, match="JAX_DEFAULT_MATMUL_PRECISION='default' is set"):
            assert rcm_jax.use_full_precision() is False  # the variable wins
        assert "HIGHEST" not in _lowered_dot()
    finally:
        jax.config.update("jax_default_matmul_precision", before)


def test_the_cli_name_is_the_runtime_function():
    assert cli.matmul_precision is runtime.matmul_precision


def test_every_command_runs_inside_it(monkeypatch):
    monkeypatch.delenv("JAX_DEFAULT_MATMUL_PRECISION", raising=False)
    seen = {}

    def fake(args):
        seen["hlo"] = _lowered_dot()
        return 0

    monkeypatch.setattr(cli, "_cmd_consistent", fake)
    assert cli.main(["consistent"]) == 0
    assert "HIGHEST" in seen["hlo"]


def test_main_sets_up_the_process_before_the_command(monkeypatch):
    """XLA's CPU flags and the headless matplotlib backend come from `main`, never from an
    import (tests/test_xla_flags.py), and before the command's first computation."""
    calls = []
    monkeypatch.setattr(runtime, "configure_xla_cpu", lambda: calls.append("xla"))
    monkeypatch.setattr(runtime, "use_headless_matplotlib", lambda: calls.append("matplotlib"))
    monkeypatch.setattr(cli, "_cmd_consistent", lambda args: calls.append("command") or 0)
    assert cli.main(["consistent"]) == 0
    assert calls == ["xla", "matplotlib", "command"]


@pytest.mark.parametrize("value", ["default", "tensorfloat32"])
def test_the_environment_variable_wins(monkeypatch, value):
    monkeypatch.setenv("JAX_DEFAULT_MATMUL_PRECISION", value)
    with runtime.matmul_precision():
        assert "HIGHEST" not in _lowered_dot()

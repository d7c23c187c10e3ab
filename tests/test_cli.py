"""`rcm-jax` commands run their float32 matrix products at full precision.

On a GPU, XLA's default precision runs float32 dots in TF32; on an H100 that moved the bench
rollout 50x further from the float64 reference (results/bench/gpu.md). The CPU ignores the
setting, so these tests read the precision off the lowered program instead of the numbers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from rcm_jax.apps import cli


def _lowered_dot() -> str:
    a = jnp.ones((3, 3), jnp.float32)
    return jax.jit(jnp.dot).lower(a, a).as_text()


def test_matmul_precision_marks_dots_highest(monkeypatch):
    monkeypatch.delenv("JAX_DEFAULT_MATMUL_PRECISION", raising=False)
    assert "HIGHEST" not in _lowered_dot()
    with cli.matmul_precision():
        assert "HIGHEST" in _lowered_dot()
    assert "HIGHEST" not in _lowered_dot()  # scoped: restored after the command


def test_every_command_runs_inside_it(monkeypatch):
    monkeypatch.delenv("JAX_DEFAULT_MATMUL_PRECISION", raising=False)
    seen = {}

    def fake(args):
        seen["hlo"] = _lowered_dot()
        return 0

    monkeypatch.setattr(cli, "_cmd_consistent", fake)
    assert cli.main(["consistent"]) == 0
    assert "HIGHEST" in seen["hlo"]


@pytest.mark.parametrize("value", ["default", "tensorfloat32"])
def test_the_environment_variable_wins(monkeypatch, value):
    monkeypatch.setenv("JAX_DEFAULT_MATMUL_PRECISION", value)
    with cli.matmul_precision():
        assert "HIGHEST" not in _lowered_dot()

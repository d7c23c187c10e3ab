"""rcm_jax sets one XLA CPU flag at import, only where it was measured and never over the user's."""

import importlib.metadata
import os
import subprocess
import sys

import pytest

from rcm_jax.apps import runtime as _xla_flags


def test_import_sets_the_flag_before_xla_starts():
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "RCM_JAX_NO_XLA_FLAGS")}
    code = (
        "import os, rcm_jax, jax; jax.numpy.zeros(1).block_until_ready(); "
        "print(os.environ['XLA_FLAGS'])"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith(_xla_flags.XLA_CPU_FLAG)


def test_user_flags_are_kept_and_extended(monkeypatch):
    monkeypatch.delenv("RCM_JAX_NO_XLA_FLAGS", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert _xla_flags._xla_cpu_flags()
    assert os.environ["XLA_FLAGS"] == (
        f"--xla_force_host_platform_device_count=2 {_xla_flags.XLA_CPU_FLAG}"
    )


def test_a_flag_the_user_named_is_left_alone(monkeypatch):
    monkeypatch.delenv("RCM_JAX_NO_XLA_FLAGS", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    assert _xla_flags._xla_cpu_flags()
    flags = os.environ["XLA_FLAGS"].split()
    assert flags[0] == "--xla_cpu_use_fusion_emitters=true"
    assert flags[1:] == list(_xla_flags.XLA_CPU_FLAGS[1:])


@pytest.mark.parametrize(
    "env",
    [
        {"XLA_FLAGS": " ".join(f.replace("false", "true") for f in _xla_flags.XLA_CPU_FLAGS)},
        {"XLA_FLAGS": "", "RCM_JAX_NO_XLA_FLAGS": "1"},
    ],
)
def test_an_explicit_choice_wins(monkeypatch, env):
    monkeypatch.delenv("RCM_JAX_NO_XLA_FLAGS", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert not _xla_flags._xla_cpu_flags()
    assert os.environ["XLA_FLAGS"] == env["XLA_FLAGS"]


@pytest.mark.parametrize("version", ["0.9.1", "0.11.2", "0.12.0", "1.0.0"])
def test_unmeasured_jaxlib_gets_no_flag(monkeypatch, version):
    """XLA aborts on a flag it does not know: only the measured jaxlib versions get it.
    (0.11.2 does abort on `--xla_cpu_use_fusion_emitters`, seen on the GPU machine.)"""
    monkeypatch.delenv("RCM_JAX_NO_XLA_FLAGS", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setattr(importlib.metadata, "version", lambda name: version)
    assert not _xla_flags._xla_cpu_flags()
    assert os.environ["XLA_FLAGS"] == ""

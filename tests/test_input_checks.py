"""Inputs that the commands check before any work: each case ends in one line that names the
option, file or key, exit status 2, nothing simulated and nothing written.

Oracles: the command's exit status and its stderr; the folder's contents after it; the
simulation and tuning entry points replaced by functions that fail the test if called.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from rcm_jax.apps import cli, files
from rcm_jax.loop import sim
from rcm_jax.loop.inputs import InputError

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = str(ROOT / "sweeps" / "scenarios" / "breathing_contact.toml")
# a folder in which no folder can be made, whatever the permission bits say (root included)
UNWRITABLE = "/proc/rcm_jax_out"
needs_proc = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux's /proc")


@pytest.fixture
def nothing_runs(monkeypatch):
    def refuse(*_, **__):
        raise AssertionError("a refused command simulated")

    for name in ("simulate", "simulate_batch", "run_batch"):
        monkeypatch.setattr(sim, name, refuse)


def _refused(argv, capsys, *expect: str) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    for text in expect:
        assert text in err[0], err[0]
    return err[0]


def test_a_tuned_file_with_a_bad_value_is_refused_naming_the_option(tmp_path, capsys, nothing_runs):
    bad = tmp_path / "tuned.toml"
    bad.write_text("[control]\nK_rcm = [-1.0, 1.0, 1.0]\n")
    out = tmp_path / "study"
    argv = ["force-study", "--out", str(out), "--tuned", str(bad)]
    _refused(argv, capsys, f"--tuned {bad}", "control.K_rcm")
    assert not out.exists()


def test_a_tuned_file_that_does_not_exist_is_refused(tmp_path, capsys, nothing_runs):
    missing = tmp_path / "tund_gains.toml"
    out = tmp_path / "study"
    _refused(["force-study", "--out", str(out), "--tuned", str(missing)], capsys, str(missing))
    assert not out.exists()


@pytest.mark.parametrize(
    "suffix, fps, bound",
    [(".gif", 1e-6, "0.0015259"), (".gif", 60.0, "50"), (".mp4", 0.5, "[1, 240]")],
)
def test_render_refuses_a_frame_rate_its_writer_cannot_store(
    tmp_path, capsys, nothing_runs, suffix, fps, bound
):
    out = tmp_path / f"v{suffix}"
    argv = ["render", SCENARIO, "--out", str(out), "--fps", str(fps)]
    _refused(argv, capsys, f"fps {fps:g}", bound)
    assert list(tmp_path.iterdir()) == []


def test_render_refuses_a_duration_without_a_logged_sample(tmp_path, capsys, nothing_runs):
    out = tmp_path / "v.mp4"
    argv = ["render", SCENARIO, "--out", str(out), "--duration", "1e-9"]
    _refused(argv, capsys, "--duration 1e-09 s", "timing.log_every")
    assert list(tmp_path.iterdir()) == []


@needs_proc
@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", SCENARIO, "--out", UNWRITABLE],
        ["render", SCENARIO, "--out", UNWRITABLE + "/v.mp4"],
        ["sweep", str(ROOT / "sweeps" / "reaction.toml"), "--out", UNWRITABLE],
        ["tune", str(ROOT / "sweeps" / "tune_default.toml"), "--out", UNWRITABLE],
        ["force-study", "--out", UNWRITABLE, "--tuned", "none"],
    ],
    ids=lambda a: a[0],
)
def test_an_output_folder_that_cannot_be_made_is_refused_naming_out(argv, capsys, nothing_runs):
    _refused(argv, capsys, "--out /proc", "cannot make a folder in /proc")


def test_check_output_dir_leaves_nothing_behind(tmp_path):
    target = tmp_path / "a" / "b"
    assert files.check_output_dir(target) == target
    assert list(tmp_path.iterdir()) == []  # its trial folder is gone, nothing was created
    (tmp_path / "f").write_text("x")
    with pytest.raises(InputError, match="lies below the file"):
        files.check_output_dir(tmp_path / "f" / "out")


def test_a_loss_that_weighs_nothing_is_refused(tmp_path, capsys, monkeypatch):
    from rcm_jax.apps import tuning

    def refuse(*_, **__):
        raise AssertionError("a refused tuning ran")

    monkeypatch.setattr(tuning, "run_tuning", refuse)
    text = (ROOT / "sweeps" / "tune_default.toml").read_text()
    head, rest = text.split("[loss]", 1)
    body, _, tail = rest.partition("\n[")
    zero = "\n".join(
        f"{line.split('=')[0].strip()} = 0.0" if "=" in line and not line.startswith("#") else line
        for line in body.splitlines()
    )
    path = tmp_path / "zero.toml"
    path.write_text(head + "[loss]" + zero + "\n[" + tail)
    out = tmp_path / "tuning"
    _refused(["tune", str(path), "--out", str(out)], capsys, f"{path} [loss]", "every weight is 0")
    assert not out.exists()


def test_load_tune_config_refuses_a_loss_that_weighs_nothing():
    from rcm_jax.apps import tuning

    doc = {"loss": dict.fromkeys(("estimation", "rcm", "task", "torque"), 0.0)}
    doc["loss"].update(joint_limit=0.0, contact=0.0, safety=0.0)
    with pytest.raises(InputError, match=r"\[loss\]: every weight is 0"):
        tuning.load_tune_config(doc)


def _scenario(tmp_path, text: str) -> str:
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("command", ["simulate", "render"])
def test_a_force_that_starts_after_the_end_is_refused(tmp_path, capsys, nothing_runs, command):
    """The default onset (1 s) in a 0.5 s run, as a user who sets only the force's kind."""
    path = _scenario(tmp_path, '[timing]\nduration = 0.5\n[force]\nkind = "sine"\n')
    out = tmp_path / ("out" if command == "simulate" else "v.mp4")
    _refused([command, path, "--out", str(out)], capsys, "force.t_on (1.0 s)", "never act")
    assert not out.exists()


def test_a_run_shorter_than_one_logged_sample_is_refused(tmp_path, capsys, nothing_runs):
    path = _scenario(tmp_path, "[timing]\nduration = 1e-9\n")
    out = tmp_path / "out"
    expect = ("timing.duration (1e-09 s)", "shorter than one logged sample")
    _refused(["simulate", path, "--out", str(out)], capsys, *expect)
    assert not out.exists()

"""Several processes on localhost (`rcm_jax.apps.cluster`): `rcm-jax sweep` and `rcm-jax tune`
started as two processes of one group (a coordinator on localhost, gloo collectives on the CPU)
against the same command in one process.

Each run is a real `rcm-jax` process (`python -m rcm_jax`), as a user starts them in two
shells; the runs are short (a few members, 20-600 ms of simulated time)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import rcm_jax
from rcm_jax.apps import files

pytestmark = pytest.mark.float32  # the CLI runs in float32

ROOT = Path(__file__).resolve().parents[1]

SWEEP = f"""
[sweep]
name = "group"
chunk = 1
seed = 3
traces = ["f_hat"]
trace_points = 4

[scenario.task]
q0 = {list(rcm_jax.Q_CONV)}
[scenario.timing]
duration = {{duration}}
log_every = 10
settle_time = 0.01
[scenario.force]
kind = "sine"
amplitude = 2.0
frequency = 3.0
t_on = 0.005
[scenario.sensing]
noise_std = 1e-5
velocity = "difference"

[vary."observer.K_0"]
values = {{k0}}
"""

TUNE = f"""
[scenario.task]
q0 = {list(rcm_jax.Q_CONV)}
[scenario.timing]
dt = 0.001
duration = 0.02
log_every = 1
settle_time = 0.01
[scenario.force]
t_on = 0.0
[scenario.observer]
K_0 = [200.0, 200.0, 200.0, 200.0, 200.0, 200.0, 200.0]
[tune]
params = ["K_0"]
steps = 2
learning_rate = 0.2
eval_every = 1
patience = 10
horizon = 0.02
seed = 0
[loss]
estimation = 1.0
rcm = 0.0
task = 0.0
torque = 0.0
joint_limit = 0.0
contact = 0.0
[set]
n_train = 4
n_val = 4
kinds = ["sine"]
frequency_hz = [3.0, 6.0]
amplitude_N = [1.0, 3.0]
noise_std = 0.0
mass_error = 0.0
coulomb_max_Nm = 0.0
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env(**extra) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", **{k: str(v) for k, v in extra.items()})
    for k in ("RCM_JAX_COORDINATOR", "RCM_JAX_NUM_PROCESSES", "RCM_JAX_PROCESS_ID"):
        if k not in extra:
            env.pop(k, None)
    return env


def _start(args, log: Path, **env) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "rcm_jax", *map(str, args)]
    with open(log, "w") as fh:
        return subprocess.Popen(cmd, cwd=ROOT, env=_env(**env), stdout=fh, stderr=subprocess.STDOUT)


def _group(args, tmp: Path, name: str, n: int = 2) -> list[subprocess.Popen]:
    """`rcm-jax ARGS` started as the n processes of one group; their logs tmp/name.<i>.log."""
    port = _port()
    return [
        _start(
            args,
            tmp / f"{name}.{i}.log",
            RCM_JAX_COORDINATOR=f"localhost:{port}",
            RCM_JAX_NUM_PROCESSES=n,
            RCM_JAX_PROCESS_ID=i,
            RCM_JAX_JOIN_TIMEOUT_S=120,
        )
        for i in range(n)
    ]


def _wait(procs, tmp: Path, name: str, timeout: float = 400) -> list[str]:
    logs = []
    for i, p in enumerate(procs):
        p.wait(timeout=timeout)
        logs.append((tmp / f"{name}.{i}.log").read_text())
    return logs


def _alone(args, tmp: Path, name: str) -> str:
    p = _start(args, tmp / f"{name}.0.log")
    (log,) = _wait([p], tmp, name)
    assert p.returncode == 0, log
    return log


def _arrays(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files if not k.startswith("__")}


def _same(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def _sweep_file(tmp: Path, n: int, duration: float) -> Path:
    path = tmp / f"group_{n}.toml"
    k0 = [20.0 * (i + 1) for i in range(n)]
    path.write_text(SWEEP.replace("{duration}", repr(duration)).replace("{k0}", str(k0)))
    return path


def test_a_two_process_sweep_writes_the_single_process_store(tmp_path):
    sweep = _sweep_file(tmp_path, 6, 0.05)
    one, two = tmp_path / "one", tmp_path / "two"
    procs = _group(["sweep", sweep, "--out", two, "--no-plot"], tmp_path, "two")
    _alone(["sweep", sweep, "--out", one, "--no-plot"], tmp_path, "one")
    logs = _wait(procs, tmp_path, "two")
    assert [p.returncode for p in procs] == [0, 0], logs
    assert "process 0 of 2" in logs[0] and "process 1 of 2" in logs[1]
    assert (one / "members.csv").read_bytes() == (two / "members.csv").read_bytes()
    _same(_arrays(one / "arrays.npz"), _arrays(two / "arrays.npz"))
    for i in range(6):  # every chunk once, by the process whose turn it was, as computed alone
        name = f"chunks/chunk_{i:05d}.npz"
        _same(_arrays(one / name), _arrays(two / name))
    meta = json.loads((two / "meta.json").read_text())
    assert meta["complete"] and meta["done_chunks"] == list(range(6))
    assert meta["runs"][-1]["processes"] == 2 and meta["runs"][-1]["chunks_done"] == 6


def test_a_killed_process_loses_only_its_unfinished_chunks(tmp_path):
    """Process 1 is killed (SIGKILL) once its first chunk is on disk; process 0 finishes its own
    share; one process run again computes only process 1's missing chunks."""
    n = 12
    sweep = _sweep_file(tmp_path, n, 0.6)
    out = tmp_path / "store"
    procs = _group(["sweep", sweep, "--out", out, "--no-plot"], tmp_path, "kill")
    first = out / "chunks" / "chunk_00001.npz"  # process 1's first (it takes 1, 3, 5, ...)
    t0 = time.monotonic()
    while not first.exists():
        assert procs[1].poll() is None, (tmp_path / "kill.1.log").read_text()
        assert time.monotonic() - t0 < 300, "process 1 wrote no chunk"
        time.sleep(0.01)
    procs[1].send_signal(signal.SIGKILL)
    logs = _wait(procs, tmp_path, "kill")
    assert procs[0].returncode == 0, logs[0]
    assert procs[1].returncode == -signal.SIGKILL
    have = set(files_of(out))
    ours = set(range(0, n, 2))
    assert ours <= have, (have, logs[0])  # process 0 finished all of its share
    theirs = have - ours
    assert 1 in theirs and len(theirs) < n // 2, theirs  # the kill landed mid-share
    stamp = {i: (out / "chunks" / f"chunk_{i:05d}.npz").stat().st_mtime_ns for i in have}
    log = _alone(["sweep", sweep, "--out", out, "--no-plot"], tmp_path, "again")
    assert f"resuming, {len(have)} of {n} chunks" in log
    assert f"{n}/{n} chunks in {out}" in log
    for i in have:  # not computed again, not rewritten
        assert (out / "chunks" / f"chunk_{i:05d}.npz").stat().st_mtime_ns == stamp[i]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] and [r["chunks_done"] for r in meta["runs"]] == [
        len(have),
        n - len(have),
    ]


def files_of(out: Path) -> list[int]:
    return sorted(int(p.stem[6:]) for p in (out / "chunks").glob("chunk_*.npz"))


STEP = """
import sys
import numpy as np
from rcm_jax.apps import cluster, runtime

cluster.join()  # from RCM_JAX_* as the CLI's; then what `rcm-jax tune` runs, without its report
from rcm_jax.apps import tuning

cfg = tuning.load_tune_config(sys.argv[1])
with runtime.matmul_precision():
    r = tuning.run_tuning(cfg, log=print)
np.savez(sys.argv[2] + f".{cluster.jax.process_index()}.npz", theta=np.asarray(r["theta"]["K_0"]),
         train=[h["train"] for h in r["history"]], val=[h["val"] for h in r["history"]])
"""


def test_a_two_process_tuning_takes_the_single_process_steps(tmp_path):
    """Two processes, each holding 2 of the 4 training members on its device, take the steps
    of one process with all 4 (`run_tuning`, what `rcm-jax tune` runs before its report): the
    same gains and losses to float32 rounding, on both processes."""
    from rcm_jax.apps import runtime, tuning
    from rcm_jax.apps.tuning import optimize

    cfg = tmp_path / "tune.toml"
    cfg.write_text(TUNE)
    script = tmp_path / "step.py"
    script.write_text(STEP)
    port = _port()
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(cfg), str(tmp_path / "two")],
            cwd=ROOT,
            env=_env(
                RCM_JAX_COORDINATOR=f"localhost:{port}",
                RCM_JAX_NUM_PROCESSES=2,
                RCM_JAX_PROCESS_ID=i,
                RCM_JAX_JOIN_TIMEOUT_S=120,
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    import jax

    with jax.enable_x64(False), runtime.matmul_precision():
        loaded = tuning.load_tune_config(cfg)
        one = tuning.run_tuning(loaded, log=lambda *_: None)
        theta0 = np.asarray(optimize.initial_state(loaded)["theta"]["K_0"])
    logs = [p.communicate(timeout=400)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], logs
    theta = np.asarray(one["theta"]["K_0"])
    assert np.abs(theta - theta0).max() > 1e-3  # the steps moved the gains
    for i in range(2):
        with np.load(tmp_path / f"two.{i}.npz") as got:
            np.testing.assert_allclose(got["theta"], theta, rtol=2e-6, atol=1e-6)
            np.testing.assert_allclose(got["train"], [h["train"] for h in one["history"]], 1e-5)
            np.testing.assert_allclose(got["val"], [h["val"] for h in one["history"]], 1e-5)


@pytest.mark.parametrize("how", ["flag", "file"])
def test_a_group_without_a_cluster_is_one_line(tmp_path, how):
    sweep = _sweep_file(tmp_path, 2, 0.05)
    if how == "file":
        sweep.write_text(sweep.read_text().replace("chunk = 1", "chunk = 1\ndistributed = true"))
    args = ["sweep", sweep, "--out", tmp_path / "out"] + (
        ["--distributed"] if how == "flag" else []
    )
    p = subprocess.run(
        [sys.executable, "-m", "rcm_jax", *map(str, args)],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2, p.stderr
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    named = "--distributed" if how == "flag" else "sweep.distributed = true"
    assert named in lines[0] and "no process group found" in lines[0]
    assert not (tmp_path / "out").exists()


def test_a_busy_store_refuses_every_process_of_a_group(tmp_path):
    sweep = _sweep_file(tmp_path, 2, 0.05)
    out = tmp_path / "busy"
    with files.store_lock(out, "sweep store"):
        procs = _group(["sweep", sweep, "--out", out, "--no-plot"], tmp_path, "busy")
        logs = _wait(procs, tmp_path, "busy", timeout=200)
    assert [p.returncode for p in procs] == [2, 2], logs
    for log in logs:
        assert "in use by" in log and "Traceback" not in log, log
    assert not (out / "chunks").exists()


@pytest.mark.parametrize(
    "flags, named",
    [
        (["--coordinator", "localhost"], "--coordinator: expected HOST:PORT"),
        (["--num-processes", "two"], "--num-processes: expected an integer"),
        (["--coordinator", "localhost:1", "--num-processes", "2"], "also needs --process-id"),
        (["--num-processes", "2", "--process-id", "2"], "--process-id: expected 0 <= id < 2"),
    ],
)
def test_group_settings_are_checked_first(tmp_path, flags, named, capsys):
    from rcm_jax.apps.cli import main

    sweep = _sweep_file(tmp_path, 2, 0.05)
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "out"), *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and named in err, err
    assert not (tmp_path / "out").exists()


def test_a_process_still_at_work_keeps_a_new_run_out(tmp_path):
    """A member of an earlier group whose process 0 has ended still holds the workers' lock: a
    new run's process 0 is refused, naming why; once it has ended, the new run may start."""
    earlier = files.shared_lock(tmp_path, "sweep store")  # the earlier group's process 1
    refused = pytest.raises(files.StoreBusyError, match="still at work")
    with earlier, refused, files.shared_lock(tmp_path, "sweep store", first=True):
        pass
    # once it has ended, a new run's process 0 takes the lock, and its own group's others join
    with files.shared_lock(tmp_path, "sweep store", first=True), files.shared_lock(tmp_path):
        pass

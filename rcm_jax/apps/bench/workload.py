"""What the bench runs on: n members of the thesis closed loop (`thesis_members`), random arm
states inside the table's limits (`random_states`, the kernel rows' inputs), and what the CPU
references read instead of rcm_jax's kernels: the parameter table in float64 NumPy and the
packaged MJCF model."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from rcm_jax.core.params import Q_CONV, load_params
from rcm_jax.loop import sim
from rcm_jax.loop.scenario import Scenario, make_scenario


def thesis_members(
    n: int, duration: float, backend: str, seed: int = 0, log_every: int = 10
) -> Scenario:
    """n members of the thesis scenario at the converged RCM pose, each with its own breathing-
    rate sine force (0.1-2 Hz, 0.5-3 N, horizontal direction) and observer gain K_0 (2-100 /s),
    drawn from a NumPy generator of `seed`, for `duration` s of backend 'model' or 'mjx'.
    Returns a Scenario whose leaves carry a leading batch axis of n."""
    sc = make_scenario(
        {
            "task": {"q0": list(Q_CONV)},
            "force": {
                "kind": "sine",
                "amplitude": 1.0,
                "frequency": 0.25,
                "t_on": min(0.1, duration / 2),
            },
            # force and metrics from 0.1 s; a shorter run (a smoke test) keeps its second half
            "timing": {
                "duration": duration,
                "log_every": log_every,
                "settle_time": min(0.1, duration / 2),
            },
            "sim": {"backend": backend},
        }
    )
    rng = np.random.default_rng(seed)
    hz = rng.uniform(0.1, 2.0, n)
    amp = rng.uniform(0.5, 3.0, n)
    ang = rng.uniform(0, 2 * np.pi, n)
    u = np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], 1)
    k0 = np.exp(rng.uniform(np.log(2.0), np.log(100.0), n))
    batch = sim.tile(sc, n)
    force = dataclasses.replace(
        batch.force,
        sine_amp=jnp.asarray(amp[:, None] * u, batch.force.sine_amp.dtype),
        sine_hz=jnp.asarray(hz, batch.force.sine_hz.dtype),
    )
    return batch.replace(
        force=force, K_0=jnp.asarray(np.repeat(k0[:, None], 7, 1), batch.K_0.dtype)
    )


@functools.cache
def table_float64() -> dict[str, np.ndarray]:
    """The packaged parameter table's `ArmParams` fields and `gravity_base` as float64 NumPy
    arrays (read in x64 whatever the session's precision; shared: do not change them)."""
    with jax.ensure_compile_time_eval(), jax.enable_x64(True):
        p = load_params()
        t = {f.name: np.asarray(getattr(p, f.name), np.float64) for f in dataclasses.fields(p)}
    return dict(t, gravity_base=t["T_world_base"][:3, :3].T @ t["gravity_world"])


LIMITS = ("q_min", "q_max", "qd_max")


def random_states(n: int, seed: int | np.random.Generator = 0, limits=None):
    """n random (q, qd, qdd), each (n, 7) float64: q rad uniform in [q_min, q_max], qd rad/s
    uniform in [-qd_max, qd_max], qdd rad/s^2 uniform in [-5, 5].

    seed: an int or a NumPy Generator (drawn from, so it advances). limits: anything with
    `q_min`, `q_max`, `qd_max` (7,) (an `ArmParams`), or None for the packaged table's.
    rcm_jax and the references are timed on these states; the tests draw theirs with it too."""
    lim = table_float64() if limits is None else {k: getattr(limits, k) for k in LIMITS}
    q_min, q_max, qd_max = (np.asarray(lim[k], np.float64) for k in LIMITS)
    rng = np.random.default_rng(seed)
    q = rng.uniform(q_min, q_max, (n, 7))
    qd = rng.uniform(-1, 1, (n, 7)) * qd_max
    qdd = rng.uniform(-5, 5, (n, 7))
    return q, qd, qdd


@functools.lru_cache(maxsize=1)
def mjcf_model():
    """The packaged MJCF as a `mujoco.MjModel`, constraint-free (as `arm.base_mjx_model`);
    loaded once per process. Shared: copy it before changing an option."""
    from rcm_jax.loop.mjcf import load_model

    return load_model(constraint_free=True)

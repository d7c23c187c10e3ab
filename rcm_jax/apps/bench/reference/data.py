"""What the CPU references read, without rcm_jax's kernels: the parameter table in float64
NumPy, the packaged MJCF model, and random arm states inside the table's limits.

Read without JAX, so that float32 JAX sessions still get the table's exact decimals.
"""

from __future__ import annotations

import functools

import numpy as np


def table_float64(path=None) -> dict[str, np.ndarray]:
    """The parameter table (`rcm_jax/data/lwr4plus.toml` or `path`) as float64 NumPy arrays.

    Keys: a, alpha, d (7,); mass (7,); com (7, 3); inertia (7, 3, 3); viscous_friction (7,);
    q_min, q_max, qd_max (7,); T_world_base (4, 4); gravity_world, gravity_base (3,).
    """
    import tomllib
    from importlib import resources
    from pathlib import Path

    from rcm_jax.core.params import inertia_from_vector

    if path is None:
        text = resources.files("rcm_jax.data").joinpath("lwr4plus.toml").read_text()
    else:
        text = Path(path).read_text()
    doc = tomllib.loads(text)
    dh, dyn, lim, world = doc["dh"], doc["dynamics"], doc["limits"], doc["world"]

    def f(x):
        return np.asarray(x, np.float64)

    T = f(world["T_world_base"])
    g = f(world["gravity"])
    return dict(
        a=f(dh["a"]),
        alpha=f(dh["alpha"]),
        d=f(dh["d"]),
        mass=f(dyn["mass"]),
        com=f(dyn["com"]),
        inertia=inertia_from_vector(dyn["inertia"]),
        viscous_friction=f(dyn["viscous_friction"]),
        q_min=f(lim["q_min"]),
        q_max=f(lim["q_max"]),
        qd_max=f(lim["qd_max"]),
        T_world_base=T,
        gravity_world=g,
        gravity_base=T[:3, :3].T @ g,
    )


def random_states(n: int, seed: int | np.random.Generator = 0, limits=None):
    """n random (q, qd, qdd), each (n, 7) float64: q rad uniform in [q_min, q_max], qd rad/s
    uniform in [-qd_max, qd_max], qdd rad/s^2 uniform in [-5, 5].

    seed: an int or a NumPy Generator (drawn from, so it advances). limits: anything with
    `q_min`, `q_max`, `qd_max` (7,) (an `ArmParams`), or None for the packaged table read in
    float64 (`table_float64`). The benchmark times rcm_jax and the references on these states;
    the tests draw theirs with the same function (tests/conftest.py)."""
    if limits is None:
        table = table_float64()
        q_min, q_max, qd_max = table["q_min"], table["q_max"], table["qd_max"]
    else:
        q_min, q_max, qd_max = (
            np.asarray(getattr(limits, k), np.float64) for k in ("q_min", "q_max", "qd_max")
        )
    rng = np.random.default_rng(seed)
    q = rng.uniform(q_min, q_max, (n, 7))
    qd = rng.uniform(-1, 1, (n, 7)) * qd_max
    qdd = rng.uniform(-5, 5, (n, 7))
    return q, qd, qdd


@functools.lru_cache(maxsize=1)
def mjcf_model():
    """The packaged MJCF as a `mujoco.MjModel`, constraint-free (as `sim.base_mjx_model`);
    loaded once per process. Shared: copy it before changing an option."""
    from rcm_jax.loop.mjcf import load_model

    return load_model(constraint_free=True)

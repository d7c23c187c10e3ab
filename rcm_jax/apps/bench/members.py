"""The bench scenario: n members of the thesis closed loop, each with its own force and gain."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from rcm_jax.core.params import Q_CONV
from rcm_jax.loop import sim
from rcm_jax.loop.scenario import Scenario, make_scenario


def thesis_members(
    n: int, duration: float, backend: str, seed: int = 0, log_every: int = 10
) -> Scenario:
    """n members of the thesis scenario at the converged RCM pose, each with its own breathing-
    rate sine force (0.1-2 Hz, 0.5-3 N, horizontal direction) and observer gain K_0 (2-100 /s).

    duration: s of simulated time; backend: 'model' or 'mjx'; seed: of the NumPy generator that
    draws the members. Returns a Scenario whose leaves carry a leading batch axis of n."""
    sc = make_scenario(
        {
            "task": {"q0": list(Q_CONV)},
            "force": {"kind": "sine", "amplitude": 1.0, "frequency": 0.25, "t_on": 0.1},
            # metrics from 0.1 s; a shorter run (a smoke test) keeps its second half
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

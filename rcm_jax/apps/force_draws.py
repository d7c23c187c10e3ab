"""Random draws over the issue's whole envelope for `rcm-jax force-study`: the recommended loop
on arms whose links are each mis-modelled by its own factor, not on the study's grid points.

Each member draws, from one seeded NumPy generator: tissue stiffness log-uniform in
DRAW_STIFFNESS and damping uniform in DRAW_DAMPING; the incision's motion, an xy sine of
DRAW_MOTION_M at DRAW_MOTION_HZ in a random direction plus a second one of up to
DRAW_MOTION2_M at DRAW_MOTION2_HZ in a random 3-D direction; each link's mass and each link's
inertia scaled by its own factor in DRAW_MASS (independently: not the common scale that
`observer.fit_scale` removes); encoder noise uniform up to NOISE with velocities by differences.
The lateral inertia error that this leaves at the RCM point (the largest |eigenvalue| of the
difference of the operational-space inertias, float64) is reported beside it: it is what
`reaction.inertia_error` must cover (`rcm_jax.loop.step.robust_bandwidth`).
"""

from __future__ import annotations

import copy

import numpy as np

DRAW_SEED = 11  # never used to choose a setting of the recommended file
DRAW_COUNT = 48
DRAW_STIFFNESS = (50.0, 5000.0)  # N/m
DRAW_DAMPING = (0.0, 20.0)  # N s/m
DRAW_MOTION_M, DRAW_MOTION_HZ = (0.002, 0.015), (0.1, 0.5)
DRAW_MOTION2_M, DRAW_MOTION2_HZ = (0.0, 0.002), (1.0, 1.5)
DRAW_MASS = (0.8, 1.2)


def draw_documents(doc: dict, noise: float, n: int = DRAW_COUNT, seed: int = DRAW_SEED):
    """n scenario documents: `doc` with one draw of the envelope each (module docstring)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = copy.deepcopy(doc)
        a1, a2, z2 = rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi), rng.uniform(-1, 1)
        amp1, amp2 = rng.uniform(*DRAW_MOTION_M), rng.uniform(*DRAW_MOTION2_M)
        r2 = np.sqrt(1.0 - z2**2)
        u2 = np.array([np.cos(a2) * r2, np.sin(a2) * r2, z2])
        d["contact"] = dict(
            d.get("contact", {}),
            stiffness=float(np.exp(rng.uniform(*np.log(DRAW_STIFFNESS)))),
            damping=float(rng.uniform(*DRAW_DAMPING)),
            motion_amp=[amp1 * np.cos(a1), amp1 * np.sin(a1), 0.0],
            motion_hz=float(rng.uniform(*DRAW_MOTION_HZ)),
            motion2_amp=(amp2 * u2).tolist(),
            motion2_hz=float(rng.uniform(*DRAW_MOTION2_HZ)),
        )
        d["mismatch"] = dict(
            mass_scale=rng.uniform(*DRAW_MASS, 7).tolist(),
            inertia_scale=rng.uniform(*DRAW_MASS, 7).tolist(),
        )
        d["sensing"] = dict(
            noise_std=float(rng.uniform(0.0, noise)),
            velocity="difference",
            seed=int(rng.integers(0, 2**31 - 1)),
        )
        out.append(d)
    return out


def inertia_errors(docs: list[dict]) -> np.ndarray:
    """(n,) kg: the largest |eigenvalue| of Lambda_true - Lambda_model at each document's q0 and
    lambda0, Lambda = (J_c B^-1 J_c^T)^-1 the RCM point's operational-space inertia (base frame,
    float64): the inertia error the force estimate reads as a force at the RCM point."""
    import jax
    import jax.numpy as jnp

    from rcm_jax.core.dynamics import crba
    from rcm_jax.core.kinematics import kinematics, tool_jacobians
    from rcm_jax.loop.arm import inputs_for
    from rcm_jax.loop.physics import simulated_params
    from rcm_jax.loop.scenario import make_scenario

    def inertia(params, q, lam):
        jac = tool_jacobians(kinematics(params, q))
        J = jac.J6 + lam * (jac.J7 - jac.J6)
        return jnp.linalg.inv(J @ jnp.linalg.solve(crba(params, q), J.T))

    out = []
    with jax.enable_x64(True):
        for d in docs:
            sc = make_scenario(d, dtype=np.float64, source="inertia error")
            inputs = inputs_for(sc)
            model = inertia(inputs.nominal, sc.q0, sc.lambda0)
            true = inertia(simulated_params(inputs.true, sc), sc.q0, sc.lambda0)
            diff = np.asarray(true - model)
            out.append(float(np.max(np.abs(np.linalg.eigvalsh(0.5 * (diff + diff.T))))))
    return np.asarray(out)

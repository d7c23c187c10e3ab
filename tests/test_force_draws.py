"""The force study's random draws of the envelope (`rcm_jax.apps.force_draws`).

Oracles: the draws stay inside their documented ranges and repeat with their seed; the
operational-space inertia error of a common scale s is (s - 1) times the model's, whose largest
eigenvalue is computed here from the arm's Jacobian and CRBA independently of the module."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from rcm_jax.apps import force_draws as fd
from rcm_jax.core.dynamics import crba
from rcm_jax.core.kinematics import kinematics, tool_jacobians
from rcm_jax.core.params import Q_CONV
from rcm_jax.loop.scenario import make_scenario


def test_the_draws_stay_in_their_ranges_and_repeat_with_their_seed():
    docs = fd.draw_documents({}, 1e-5, n=32, seed=3)
    again = fd.draw_documents({}, 1e-5, n=32, seed=3)
    assert docs == again and docs != fd.draw_documents({}, 1e-5, n=32, seed=4)
    for d in docs:
        c = d["contact"]
        assert fd.DRAW_STIFFNESS[0] <= c["stiffness"] <= fd.DRAW_STIFFNESS[1]
        assert fd.DRAW_DAMPING[0] <= c["damping"] <= fd.DRAW_DAMPING[1]
        amp = np.linalg.norm(c["motion_amp"])
        assert fd.DRAW_MOTION_M[0] <= amp <= fd.DRAW_MOTION_M[1] and c["motion_amp"][2] == 0
        assert np.linalg.norm(c["motion2_amp"]) <= fd.DRAW_MOTION2_M[1]
        assert fd.DRAW_MOTION_HZ[0] <= c["motion_hz"] <= fd.DRAW_MOTION_HZ[1]
        assert fd.DRAW_MOTION2_HZ[0] <= c["motion2_hz"] <= fd.DRAW_MOTION2_HZ[1]
        for key in ("mass_scale", "inertia_scale"):
            assert np.all(
                (np.array(d["mismatch"][key]) >= 0.8) & (np.array(d["mismatch"][key]) <= 1.2)
            )
        assert 0.0 <= d["sensing"]["noise_std"] <= 1e-5
        make_scenario(d, source="draw")  # every draw is a valid scenario
    # links drawn one by one: no draw is a common scale
    assert all(np.ptp(d["mismatch"]["mass_scale"]) > 0.05 for d in docs)


@pytest.mark.parametrize("s", [0.8, 1.15])
def test_a_common_scale_gives_that_fraction_of_the_inertia(params, s):
    doc = {"task": {"q0": list(Q_CONV)}}  # the converged posture (q = 0 is singular)
    doc["mismatch"] = {"mass_scale": [s] * 7, "inertia_scale": [s] * 7}
    got = fd.inertia_errors([doc])[0]
    sc = make_scenario(doc, dtype=np.float64)
    jac = tool_jacobians(kinematics(params, sc.q0))
    J = jac.J6 + sc.lambda0 * (jac.J7 - jac.J6)
    lam = np.linalg.inv(np.asarray(J @ jnp.linalg.solve(crba(params, sc.q0), J.T)))
    assert got == pytest.approx(abs(s - 1.0) * np.linalg.eigvalsh(lam).max(), rel=1e-6)

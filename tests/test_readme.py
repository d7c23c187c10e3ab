"""The README's Python example runs as written and produces what it claims."""

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


@pytest.mark.float32
def test_readme_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    assert len(blocks) >= 2, "README should show the pure functions and the closed loop"
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102
    assert namespace["taus"].shape == (1024, 7)
    assert namespace["xdot"].shape == (8,)
    # gradient at the singular start must be finite (DLS)
    assert np.all(np.isfinite(np.asarray(namespace["dgains"].K_rcm)))
    # one kinematics pass: the forward-mode pass gives the CRBA matrix exactly, and Bdot
    assert float(np.max(np.abs(np.asarray(namespace["mass"].B - namespace["B"])))) == 0.0
    assert namespace["mass"].Bdot.shape == (7, 7)
    # the matrix-free products: B qd, Bdot qd and B u equal the matrices' to float32 rounding
    mass, mom, B = namespace["mass"], namespace["mom"], np.asarray(namespace["B"])
    qd = np.asarray(namespace["qd"])
    np.testing.assert_allclose(np.asarray(mom.p), B @ qd, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(mom.p_dot), np.asarray(mass.Bdot) @ qd, rtol=1e-4, atol=1e-6
    )
    tau_ct = np.asarray(namespace["tau_ct"])
    np.testing.assert_allclose(
        tau_ct, B @ np.ones(7) + np.asarray(namespace["n"]), rtol=1e-4, atol=1e-5
    )
    # closed loop: a faster observer tracks a 0.25 Hz force better (first-order lag ~ w/K_0)
    err = np.asarray(namespace["m"].estimation_rms_rel)
    assert namespace["traj"].f_hat.shape == (3, 200, 3)
    assert err[0] > err[1] > err[2]

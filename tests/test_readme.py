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
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102
    assert namespace["taus"].shape == (1024, 7)
    assert namespace["xdot"].shape == (8,)
    # gradient at the singular start must be finite (DLS)
    assert np.all(np.isfinite(np.asarray(namespace["dgains"].K_rcm)))

"""The committed result stores were computed by the code in this checkout.

A sweep store (`results/<name>/meta.json`) and a tuning checkpoint (`results/*/checkpoint.pkl`)
record the digest of rcm_jax's numeric layers and of their application's package
(`rcm_jax.apps.provenance.code_digest`). Rerunning
their command refuses a store of other code, so a stale committed store would both misstate
where its numbers came from and break the README's commands. After an edit to a numerical
module, rerun the stores (the README names each command).
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest

from rcm_jax.apps import provenance

RESULTS = Path(__file__).resolve().parents[1] / "results"
STORES = sorted(RESULTS.glob("*/meta.json")) + sorted(RESULTS.glob("*/checkpoint.pkl"))


def _code_hash(path: Path) -> str | None:
    if path.suffix == ".json":
        return json.loads(path.read_text()).get("code_hash")
    with open(path, "rb") as fh:
        return pickle.load(fh).get("code_hash")


def test_there_are_committed_stores():
    assert len(STORES) >= 5, STORES  # four sweeps and the CPU tuning run ship with the repo


@pytest.mark.parametrize("path", STORES, ids=lambda p: str(p.relative_to(RESULTS)))
def test_committed_store_was_computed_by_this_code(path):
    code = provenance.SWEEP_CODE if path.suffix == ".json" else provenance.TUNING_CODE
    assert _code_hash(path) == provenance.code_digest(*code), (
        f"{path.relative_to(RESULTS.parent)} was computed by other rcm_jax code: rerun it"
    )

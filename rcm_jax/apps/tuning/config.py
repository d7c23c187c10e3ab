"""The tuning file of `rcm-jax tune` (sections [scenario], [tune], [loss], [set]), validated
with errors that name the key, and the scenario sets its [set] section describes.

The numbers of a tuning checkpoint depend on this module (the sets, the horizon), so it is one
of `rcm_jax.apps.provenance.TUNING_CODE`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import numpy as np

from rcm_jax.apps.tuning.loss import TUNABLE, LossWeights
from rcm_jax.loop import budget, sim
from rcm_jax.loop.budget import DEFAULT_LIMITS, Limits
from rcm_jax.loop.inputs import InputError, read_toml, shown
from rcm_jax.loop.scenario import check_value, make_scenario, validate

# key: (kind, shape, default, check, high)
_TUNE_SCHEMA = {
    "params": ("str_list", None, ["K_rcm", "K_t", "K_0"], None, None),
    "steps": ("int", (), 30, "pos", 100_000),
    "learning_rate": ("float", (), 0.1, "pos", 100.0),  # steps of log-gains
    "schedule": ("str", (), "cosine", ("cosine", "constant"), None),
    "clip_norm": ("float", (), 1.0, "pos", None),
    "eval_every": ("int", (), 5, "pos", 100_000),
    "patience": ("int", (), 4, "pos", 100_000),
    "horizon": ("float", (), 4.0, "pos", 1e6),  # s: after the default settle_time of 2 s
    "seed": ("int", (), 0, "nonneg", 2**31 - 1),
}
_SET_SCHEMA = {
    "n_train": ("int", (), 8, "pos", None),
    "n_val": ("int", (), 8, "pos", None),
    "kinds": ("str_list", None, ["sine", "breathing_heartbeat", "constant"], None, None),
    "frequency_hz": ("float", (2,), [0.2, 1.5], "pos", None),
    "amplitude_N": ("float", (2,), [0.5, 3.0], "pos", None),
    "noise_std": ("float", (), 2e-5, "nonneg", 1.0),
    "mass_error": ("float", (), 0.05, "nonneg", 0.99),
    "coulomb_max_Nm": ("float", (), 0.2, "nonneg", None),
    "incision_motion_m": ("float", (2,), [0.0, 0.005], "nonneg", None),
    # [0, 0]: the scenario's contact.motion_hz; else a uniform draw per member
    "motion_hz": ("float", (2,), [0.0, 0.0], "nonneg", None),
    # 0: every member has noise_std; else noise_std is drawn uniform in [0, noise_max] rad
    "noise_max": ("float", (), 0.0, "nonneg", 1.0),
    # [0, 0]: the scenario's contact stiffness (N/m) and damping (N s/m); else per contact
    # member a log-uniform draw of the stiffness and a uniform one of the damping
    "stiffness_N_per_m": ("float", (2,), [0.0, 0.0], "nonneg", 1e6),
    "damping_Ns_per_m": ("float", (2,), [0.0, 0.0], "nonneg", 1e4),
}
# [low, high] of a uniform draw
_RANGES = (
    "frequency_hz",
    "amplitude_N",
    "incision_motion_m",
    "motion_hz",
    "stiffness_N_per_m",
    "damping_Ns_per_m",
)
# "contact": a member with the scenario's trocar contact and no tool force; when the kinds name it,
# the members of the other kinds have no contact (the tissue and the tool force apart, so an
# admittance on the estimate is not taught to balance one against the other)
_KINDS = ("constant", "square", "sine", "heartbeat", "breathing_heartbeat", "contact")


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A validated tuning file: the [tune] settings, the loss weights, the [set] section and
    the [scenario] the members start from."""

    params: tuple[str, ...]
    steps: int
    learning_rate: float
    schedule: str
    clip_norm: float
    eval_every: int
    patience: int
    horizon: float
    seed: int
    weights: LossWeights
    set: dict
    scenario: dict  # validated scenario config (sections) the members start from
    source_hash: str  # 16 hex digits of sha256 of the parsed file: the checkpoint's owner


def _section(doc, name, schema, source):
    """The keys of section `name` of `doc`, checked against `schema`, defaults filled in."""
    given = doc.get(name, {})
    if not isinstance(given, dict):
        raise InputError(f"{source}: [{name}] must be a table, got {shown(given)}")
    for key in given:
        if key not in schema:
            raise InputError(
                f"{source}: unknown key {name}.{key}; expected one of {sorted(schema)}"
            )
    out = {}
    for key, (kind, shape, default, check, high) in schema.items():
        value = given.get(key, default)
        where = f"{source}: {name}.{key}"
        if kind != "str_list":
            check_value(where, value, kind, shape, check, high)
        elif not (isinstance(value, list) and value and all(isinstance(v, str) for v in value)):
            raise InputError(f"{where}: expected a non-empty list of strings, got {shown(value)}")
        if key in _RANGES and value[0] > value[1]:
            raise InputError(f"{where}: expected [low, high] with low <= high, got {shown(value)}")
        out[key] = value
    return out


def load_tune_config(
    doc: dict | str | Path, source: str | None = None, limits: Limits = DEFAULT_LIMITS
) -> TuneConfig:
    """Validate a tuning file (path or parsed dict); errors (`InputError`) name the file and
    the key. The run's size (members x steps of every loss evaluation, gradients counted
    twice) is checked against `limits` before anything is built."""
    if not isinstance(doc, dict):
        path = Path(doc)
        source = source or str(path)
        doc, _ = read_toml(path, source)
    source = source or "tune"
    for name in doc:
        if name not in ("scenario", "tune", "loss", "set"):
            raise InputError(
                f"{source}: unknown section [{name}]; expected scenario, tune, loss, set"
            )
    tune = _section(doc, "tune", _TUNE_SCHEMA, source)
    sset = _section(doc, "set", _SET_SCHEMA, source)
    loss_doc = doc.get("loss", {})
    if not isinstance(loss_doc, dict):
        raise InputError(f"{source}: [loss] must be a table, got {shown(loss_doc)}")
    names = {f.name for f in dataclasses.fields(LossWeights)}
    for key in loss_doc:
        if key not in names:
            raise InputError(f"{source}: unknown key loss.{key}; expected one of {sorted(names)}")
    try:
        weights = LossWeights(**loss_doc)
    except ValueError as err:
        raise InputError(f"{source}: {err}") from None
    if not any(getattr(weights, n) for n in names - {"worst_fraction"}):
        raise InputError(f"{source} [loss]: every weight is 0; the loss would weigh nothing")
    for k in sset["kinds"]:
        if k not in _KINDS:
            raise InputError(f"{source}: set.kinds: unknown {k!r}; expected from {list(_KINDS)}")
    for p in tune["params"]:
        if p not in TUNABLE:
            raise InputError(f"{source}: tune.params: unknown {p!r}; expected from {list(TUNABLE)}")
    if len(set(tune["params"])) != len(tune["params"]):
        raise InputError(f"{source}: tune.params: duplicate names in {tune['params']}")
    scen = validate(doc.get("scenario", {}), f"{source} [scenario]", limits)
    dt, every = scen["timing"]["dt"], scen["timing"]["log_every"]
    n_steps = tune["horizon"] / dt
    if abs(n_steps - round(n_steps)) > 1e-6 * max(1.0, n_steps) or round(n_steps) % every:
        raise InputError(
            f"{source}: tune.horizon ({tune['horizon']} s) must be a multiple of "
            f"scenario.timing.dt * log_every ({dt} s * {every})"
        )
    if tune["horizon"] > scen["timing"]["duration"] + 1e-9:
        raise InputError(
            f"{source}: tune.horizon ({tune['horizon']} s) is longer than the scenario "
            f"(scenario.timing.duration = {scen['timing']['duration']} s)"
        )
    if scen["timing"]["settle_time"] >= tune["horizon"]:
        raise InputError(
            f"{source}: scenario.timing.settle_time ({scen['timing']['settle_time']} s) must "
            f"lie before tune.horizon ({tune['horizon']} s): the loss's window would be empty"
        )
    if scen["force"]["t_on"] >= tune["horizon"]:
        raise InputError(
            f"{source}: scenario.force.t_on ({scen['force']['t_on']} s) must lie before "
            f"tune.horizon ({tune['horizon']} s): the estimation term's window would be empty"
        )
    members = sset["n_train"] + sset["n_val"]
    horizon = dict(scen, timing=dict(scen["timing"], duration=tune["horizon"]))
    size = budget.scenario_size(horizon, members)
    evaluations = 3 * tune["steps"] + 2  # a gradient costs about two rollouts, +1 evaluation
    size = dataclasses.replace(size, physics_steps=size.physics_steps * evaluations)
    size.check(limits, source, "the tuning run")
    digest = hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()
    tune["params"] = tuple(tune["params"])
    return TuneConfig(**tune, weights=weights, set=sset, scenario=scen, source_hash=digest[:16])


def scenario_set(cfg: TuneConfig, n: int, seed: int):
    """A batch of n scenarios (a Scenario whose leaves carry a leading axis of n): force kinds,
    frequencies, amplitudes, noise seeds and mismatch drawn from `cfg.set` with a NumPy
    generator seeded by `seed`."""
    s = cfg.set
    rng = np.random.default_rng(seed)
    members = []
    for i in range(n):
        kind = s["kinds"][i % len(s["kinds"])]
        split = "contact" in s["kinds"]
        ang = rng.uniform(0, 2 * np.pi)
        u = [float(np.cos(ang)), float(np.sin(ang)), 0.0]
        m_err = s["mass_error"]
        over = {sec: dict(v) for sec, v in cfg.scenario.items()}
        over["timing"] = dict(over["timing"], duration=cfg.horizon)
        over["force"] = dict(
            over["force"],
            kind=kind,
            direction=u,
            frequency=float(rng.uniform(*s["frequency_hz"])),
            amplitude=float(rng.uniform(*s["amplitude_N"])),
            amplitude2=0.25 * float(rng.uniform(*s["amplitude_N"])),
        )
        if kind == "contact":  # the draws above are kept, so the other members draw as before
            over["force"].update(kind="none", amplitude=0.0, amplitude2=0.0)
        over["sensing"] = dict(
            over["sensing"], noise_std=s["noise_std"], seed=int(rng.integers(0, 2**31 - 1))
        )
        over["mismatch"] = dict(
            over["mismatch"],
            mass_scale=rng.uniform(1 - m_err, 1 + m_err, 7).tolist(),
            inertia_scale=rng.uniform(1 - m_err, 1 + m_err, 7).tolist(),
            coulomb=rng.uniform(0, s["coulomb_max_Nm"], 7).tolist(),
        )
        if over["contact"]["stiffness"] > 0:
            amp = float(rng.uniform(*s["incision_motion_m"]))
            over["contact"] = dict(over["contact"], motion_amp=[amp * u[0], amp * u[1], 0.0])
            if split and kind != "contact":
                over["contact"]["stiffness"] = 0.0
        # drawn only when set, after the other draws: a file without them draws as before
        if s["motion_hz"][1] > 0 and over["contact"]["stiffness"] > 0:
            over["contact"]["motion_hz"] = float(rng.uniform(*s["motion_hz"]))
        if s["noise_max"] > 0:
            over["sensing"]["noise_std"] = float(rng.uniform(0.0, s["noise_max"]))
        if s["stiffness_N_per_m"][1] > 0 and over["contact"]["stiffness"] > 0:
            lo, hi = (math.log(max(v, 1e-9)) for v in s["stiffness_N_per_m"])
            over["contact"]["stiffness"] = float(math.exp(rng.uniform(lo, hi)))
        if s["damping_Ns_per_m"][1] > 0 and over["contact"]["stiffness"] > 0:
            over["contact"]["damping"] = float(rng.uniform(*s["damping_Ns_per_m"]))
        members.append(make_scenario(over, source=f"set member {i}"))
    return sim.stack(members)

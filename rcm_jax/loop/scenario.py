"""Closed-loop scenario: a frozen pytree of everything one rollout needs, and its TOML loader.

Array fields are traced leaves (any may carry a batch axis under `simulate_batch`); sizes, modes
and timing that fix the program's shape are static metadata. Which attribute is which, every
key of a scenario file, its default (the thesis's own run, `[thesis_scenario]` of the packaged
`lwr4plus.toml`), check and unit are declared once, in `rcm_jax.loop.schema`; this module holds
the pytree and the edge that reads files. Validation happens here, with messages that name the
TOML key.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rcm_jax.core import profiles
from rcm_jax.core.params import lwr4plus
from rcm_jax.core.rcm import ControlOptions, RCMGains
from rcm_jax.loop import schema
from rcm_jax.loop.schema import check_value

__all__ = [
    "Scenario",
    "check_value",
    "load_fragment",
    "load_scenario",
    "make_scenario",
    "merge_config",
    "scenario_from_config",
    "validate",
]

_STATIC = schema.static_defaults()  # the schema's defaults of the static attributes


def _registered(cls):
    """Register `cls` as a pytree whose static metadata are exactly the schema's static
    attributes (`schema.STATIC_ATTRIBUTES`) and whose leaves are the traced ones, in the class's
    field order; TypeError if the class and the schema disagree on an attribute."""
    names = [f.name for f in dataclasses.fields(cls)]
    declared = schema.STATIC_ATTRIBUTES | schema.TRACED_ATTRIBUTES
    if set(names) != declared:
        raise TypeError(
            f"{cls.__name__} and the scenario schema disagree: attributes without a schema "
            f"field {sorted(set(names) - declared)}, schema targets that are no attribute "
            f"{sorted(declared - set(names))}"
        )
    return jax.tree_util.register_dataclass(
        cls,
        data_fields=[n for n in names if n not in schema.STATIC_ATTRIBUTES],
        meta_fields=[n for n in names if n in schema.STATIC_ATTRIBUTES],
    )


@_registered
@dataclasses.dataclass(frozen=True)
class Scenario:
    """One closed-loop run. Units SI; world frame unless named otherwise.

    Task: trocar_world (3,) m; q0 (7,) rad; lambda0 (); schedule_times (K,) s and
    schedule_values (K,) the lambda_d schedule; gamma_d () rad penetration angle; psi_d_world ()
    rad azimuth of P6 around the trocar. Control: gains (RCMGains); K_P (7,) 1/s^2 and K_D (7,) 1/s
    of the computed-torque joint controller; K_0 (7,) 1/s observer gains. Environment: force
    (ForceProfile, N at the RCM point); contact (TrocarContact). Reaction: K_react () m/(N*s)
    (admittance), reaction_threshold () N, reaction_step () m and reaction_period () s (thesis
    threshold-step: one step per period, 50 ms being V-REP's default simulation step).
    Sensing: noise_std () rad encoder noise, seed () int. Mismatch of the simulated arm against
    the controller's model: mass_scale, com_scale, inertia_scale (7,) factors; joint_damping (7,)
    N*m*s/rad and coulomb (7,) N*m unmodelled friction. settle_time () s: metrics start here.
    Static: dt s, n_substeps, duration s, log_every, reaction ('off'|'threshold'|'admittance'),
    velocity ('true'|'difference'), options (ControlOptions), backend ('model'|'mjx').
    The scenario-file key behind each attribute: `rcm_jax.loop.schema.FIELDS`.
    """

    trocar_world: jax.Array
    q0: jax.Array
    lambda0: jax.Array
    schedule_times: jax.Array
    schedule_values: jax.Array
    gamma_d: jax.Array
    psi_d_world: jax.Array
    gains: RCMGains
    K_P: jax.Array
    K_D: jax.Array
    K_0: jax.Array
    force: profiles.ForceProfile
    contact: profiles.TrocarContact
    K_react: jax.Array
    reaction_threshold: jax.Array
    reaction_step: jax.Array
    reaction_period: jax.Array
    noise_std: jax.Array
    seed: jax.Array
    mass_scale: jax.Array
    com_scale: jax.Array
    inertia_scale: jax.Array
    joint_damping: jax.Array
    coulomb: jax.Array
    settle_time: jax.Array
    dt: float = _STATIC["dt"]
    n_substeps: int = _STATIC["n_substeps"]
    duration: float = _STATIC["duration"]
    log_every: int = _STATIC["log_every"]
    reaction: str = _STATIC["reaction"]
    velocity: str = _STATIC["velocity"]
    options: ControlOptions = _STATIC["options"]
    backend: str = _STATIC["backend"]

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    def replace(self, **changes) -> Scenario:
        return dataclasses.replace(self, **changes)


def validate(doc: dict, source: str = "scenario") -> dict:
    """Check a scenario document (parsed TOML) and fill defaults; returns {section: {key: value}}.

    Raises ValueError naming `section.key` for unknown keys, wrong types and out-of-range values.
    """
    if not isinstance(doc, dict):
        raise ValueError(f"{source}: expected a table of sections")
    schema.check_keys(doc, source)
    out: dict[str, dict[str, Any]] = {}
    for section, fields in schema.SECTIONS.items():
        out[section] = {}
        given = doc.get(section, {})
        for key, f in fields.items():
            value = given.get(key, f.default_value)
            out[section][key] = f.check_value(value, f"{source}: {section}.{key}")
    _cross_checks(out, source)
    return out


class _Geometry(NamedTuple):
    base_height: float  # m, the base above the world origin (T_world_base z, eq. 5.8)
    tool: float  # m, P6 to the tool tip P7 along z7 (flange + tool)
    reach: float  # m, shoulder to wrist (d3 + d5)


@functools.cache
def _lwr_geometry() -> _Geometry:
    """The LWR 4+ lengths the reachability check needs, read from the parameters and rounded
    to the micrometre, so that they (and the messages) do not depend on the precision the
    parameters were loaded in (float32: 0.3105 -> 0.31049999594688416)."""
    p = lwr4plus()
    lengths = (p.T_world_base[2, 3], p.tool_offset, p.d[2] + p.d[4])
    return _Geometry(*(round(float(x), 6) for x in lengths))


def _cross_checks(cfg: dict, source: str):
    task, timing = cfg["task"], cfg["timing"]
    if len(task["lambda_schedule"]) != len(task["lambda_schedule_times"]):
        raise ValueError(
            f"{source}: task.lambda_schedule and task.lambda_schedule_times must have equal "
            f"lengths ({len(task['lambda_schedule'])} != {len(task['lambda_schedule_times'])})"
        )
    times = task["lambda_schedule_times"]
    if times[0] != 0 or any(b <= a for a, b in zip(times, times[1:], strict=False)):
        raise ValueError(f"{source}: task.lambda_schedule_times must start at 0 and increase")
    dt = timing["dt"]
    k0dt = np.asarray(cfg["observer"]["K_0"]) * dt
    if np.any(k0dt >= 2):
        i = int(np.argmax(k0dt >= 2))
        raise ValueError(
            f"{source}: observer.K_0[{i}] * timing.dt = {k0dt[i]:.3g}; the discrete observer "
            "needs K_0 dt < 2 (stable) and < 1 (no ringing)"
        )
    n = timing["duration"] / dt
    if abs(n - round(n)) > 1e-6 * max(1.0, n):
        raise ValueError(f"{source}: timing.duration must be a multiple of timing.dt")
    if round(n) % timing["log_every"]:
        raise ValueError(
            f"{source}: timing.log_every ({timing['log_every']}) must divide the number of "
            f"steps ({round(n)})"
        )
    # Reachability: P6 at the largest lambda_d must lie within the arm's shoulder-wrist reach.
    geo = _lwr_geometry()
    trocar_base_z = task["trocar_world"][2] - geo.base_height
    horiz = math.hypot(task["trocar_world"][0], task["trocar_world"][1])
    g = math.radians(task["gamma_deg"])
    L = geo.tool
    for lam in task["lambda_schedule"] + [task["lambda0"]]:
        # P6 on the side toward the base (psi default): conservative distance estimate
        dx = horiz - lam * L * math.cos(g)
        dz = trocar_base_z + lam * L * math.sin(g)
        if math.hypot(dx, dz) > geo.reach:
            raise ValueError(
                f"{source}: task.trocar_world {task['trocar_world']} is unreachable: P6 would lie "
                f"{math.hypot(dx, dz):.3f} m from the shoulder at lambda_d = {lam} "
                f"(reach {geo.reach} m)"
            )


def scenario_from_config(cfg: dict, dtype=None) -> Scenario:
    """Build a `Scenario` from a validated config (see `validate`); where each key lands is
    declared in `rcm_jax.loop.schema.FIELDS`."""
    return Scenario(**schema.scenario_values(cfg, dtype or jnp.zeros(()).dtype))


def make_scenario(overrides: dict | None = None, dtype=None, source: str = "scenario") -> Scenario:
    """A scenario from thesis defaults plus `overrides` ({section: {key: value}}), validated."""
    return scenario_from_config(validate(overrides or {}, source), dtype)


def load_fragment(path: str | Path) -> dict:
    """A scenario TOML fragment ({section: {key: value}}, e.g. `rcm-jax tune`'s tuned_gains.toml)
    whose sections and keys are checked against the scenario schema (values are checked when
    the fragment is merged into a scenario)."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from err
    schema.check_keys(doc, str(path))
    return doc


def merge_config(base: dict, over: dict) -> dict:
    """{section: {key: value}} of `base` with `over`'s keys replacing base's, section by section."""
    out = {k: dict(v) for k, v in base.items()}
    for section, body in over.items():
        out.setdefault(section, {}).update(body)
    return out


def load_scenario(path: str | Path, dtype=None) -> Scenario:
    """Read and validate a scenario TOML file (errors name the file and the key)."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from err
    return make_scenario(doc, dtype, source=str(path))

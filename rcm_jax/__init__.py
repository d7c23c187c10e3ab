"""rcm_jax: programmable Remote Center of Motion for the KUKA LWR 4+ as batched, differentiable JAX.

Pure functions take the arm parameters first and work on one arm; batch with `jax.vmap`.

This module is the curated public API over three layers, each importing only those below it:

- `rcm_jax.core`: pure functions of one arm (parameters, kinematics, dynamics, RCM law,
  observer, force profiles, identification);
- `rcm_jax.loop`: the closed loop (scenario, step, physics backends, rollouts, metrics, MJCF);
- `rcm_jax.apps`: the applications (tuning, sweeps, benchmarks, experiments, plots, CLI).

The core's names are imported here; the closed loop's load on first use (a module
`__getattr__`), so `import rcm_jax` stays light and reads no file. Importing rcm_jax changes
nothing in the process (no environment variable, no matplotlib backend, no x64). What the CLI
sets up is one call each: `configure_xla_cpu()` (XLA's CPU flags; before the first JAX
computation), `use_headless_matplotlib()` and the `matmul_precision()` context (full float32
matrix products; on a GPU XLA's default is TF32), which `use_full_precision()` sets for the whole
process in one call.

The modules of the flat package that preceded the layers keep their old paths
(`from rcm_jax import sim`, `from rcm_jax.metrics import batch_metrics`): each such path
resolves to its module in the layers (`rcm_jax.loop.sim`, `rcm_jax.loop.metrics`).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys

from rcm_jax.apps.runtime import (
    XLA_CPU_FLAG,
    XLA_CPU_FLAGS,
    configure_xla_cpu,
    matmul_precision,
    use_full_precision,
    use_headless_matplotlib,
)
from rcm_jax.core.dynamics import (
    MassMatrixPass,
    MomentumPass,
    beta,
    coriolis_matrix,
    coriolis_torque,
    crba,
    forward_dynamics,
    gravity_torque,
    mass_matrix,
    mass_matrix_and_derivative,
    mass_matrix_dot_qd,
    mass_matrix_ne,
    mass_times,
    momentum_and_derivative,
    rnea,
)
from rcm_jax.core.kinematics import (
    Kinematics,
    ToolJacobians,
    azimuth_world_to_base,
    base_to_world,
    dh_transform,
    forward_kinematics,
    geometric_jacobian,
    p6_p7,
    p6_p7_jacobians,
    tool_jacobians,
    world_to_base,
)
from rcm_jax.core.observer import (
    ObserverState,
    force_from_residual,
    observer_init,
    observer_update,
)
from rcm_jax.core.params import (
    Q_CONV,
    ArmParams,
    inertia_consistency,
    load_params,
    lwr4plus,
    make_params,
    require_consistent,
)
from rcm_jax.core.profiles import (
    ForceProfile,
    TrocarContact,
    breathing_heartbeat,
    constant,
    contact_force,
    force_at,
    no_contact,
    no_force,
    ramp,
    sine,
    square,
)
from rcm_jax.core.rcm import (
    ControlOptions,
    RCMGains,
    RCMInfo,
    RCMTarget,
    joint_range_cost,
    p6_target,
    penetration_angle,
    pinv_dls,
    pinv_exact,
    rcm_control,
    rcm_jacobian,
    rcm_jacobian_of,
    rcm_point,
    rcm_point_of,
    scheduled_value,
    thesis_gains,
)

__version__ = "0.3.0"

# Public names loaded on first use: name -> the module that defines it.
_LAZY = {
    "physically_consistent": "rcm_jax.core.identification",  # pulls in optax
    **dict.fromkeys(
        ("KinematicLog", "LambdaSchedule", "simulate_kinematic"), "rcm_jax.loop.kinematic_sim"
    ),
    **dict.fromkeys(("Scenario", "load_scenario", "make_scenario"), "rcm_jax.loop.scenario"),
    **dict.fromkeys(
        ("Models", "Trajectory", "rollout", "simulate", "simulate_batch", "stack", "tile"),
        "rcm_jax.loop.sim",
    ),
    **dict.fromkeys(("Metrics", "batch_metrics", "trajectory_metrics"), "rcm_jax.loop.metrics"),
    "LossWeights": "rcm_jax.apps.tuning.loss",  # the tuning loss's weights (a static pytree)
    **dict.fromkeys(("render_scenario", "render_trajectory"), "rcm_jax.apps.render"),  # video
}

# The flat package's modules (before the layers) -> their modules now.
_FLAT_MODULES = {
    "params": "rcm_jax.core.params",
    "kinematics": "rcm_jax.core.kinematics",
    "dynamics": "rcm_jax.core.dynamics",
    "rcm": "rcm_jax.core.rcm",
    "observer": "rcm_jax.core.observer",
    "profiles": "rcm_jax.core.profiles",
    "identification": "rcm_jax.core.identification",
    "scenario": "rcm_jax.loop.scenario",
    "sim": "rcm_jax.loop.sim",
    "kinematic_sim": "rcm_jax.loop.kinematic_sim",
    "metrics": "rcm_jax.loop.metrics",
    "mjcf": "rcm_jax.loop.mjcf",
    "progress": "rcm_jax.loop.progress",
    "tune": "rcm_jax.apps.tuning.loss",
    "tune_run": "rcm_jax.apps.tuning.run",
    "sweep": "rcm_jax.apps.sweep",
    "bench": "rcm_jax.apps.bench.suite",
    "bench_ref": "rcm_jax.apps.bench.reference",
    "experiments": "rcm_jax.apps.experiments",
    "reproduce": "rcm_jax.apps.reproduce",
    "plots": "rcm_jax.apps.plots.common",
    "plots_sweep": "rcm_jax.apps.plots.sweep",
    "plots_thesis": "rcm_jax.apps.plots.thesis",
    "provenance": "rcm_jax.apps.provenance",
    "cli": "rcm_jax.apps.cli",
}

__all__ = [
    "Q_CONV",
    "XLA_CPU_FLAG",
    "XLA_CPU_FLAGS",
    "azimuth_world_to_base",
    "base_to_world",
    "batch_metrics",
    "beta",
    "breathing_heartbeat",
    "configure_xla_cpu",
    "constant",
    "contact_force",
    "coriolis_matrix",
    "coriolis_torque",
    "crba",
    "dh_transform",
    "force_at",
    "force_from_residual",
    "forward_dynamics",
    "forward_kinematics",
    "geometric_jacobian",
    "gravity_torque",
    "inertia_consistency",
    "joint_range_cost",
    "load_params",
    "load_scenario",
    "lwr4plus",
    "make_params",
    "make_scenario",
    "mass_matrix",
    "mass_matrix_and_derivative",
    "mass_matrix_dot_qd",
    "mass_matrix_ne",
    "mass_times",
    "matmul_precision",
    "momentum_and_derivative",
    "no_contact",
    "no_force",
    "observer_init",
    "observer_update",
    "p6_p7",
    "p6_p7_jacobians",
    "p6_target",
    "penetration_angle",
    "physically_consistent",
    "pinv_dls",
    "pinv_exact",
    "ramp",
    "rcm_control",
    "rcm_jacobian",
    "rcm_jacobian_of",
    "rcm_point",
    "rcm_point_of",
    "render_scenario",
    "render_trajectory",
    "require_consistent",
    "rnea",
    "rollout",
    "scheduled_value",
    "simulate",
    "simulate_batch",
    "simulate_kinematic",
    "sine",
    "square",
    "stack",
    "thesis_gains",
    "tile",
    "tool_jacobians",
    "trajectory_metrics",
    "use_full_precision",
    "use_headless_matplotlib",
    "world_to_base",
    "ArmParams",
    "ControlOptions",
    "ForceProfile",
    "KinematicLog",
    "Kinematics",
    "LambdaSchedule",
    "LossWeights",
    "MassMatrixPass",
    "Metrics",
    "Models",
    "MomentumPass",
    "ObserverState",
    "RCMGains",
    "RCMInfo",
    "RCMTarget",
    "Scenario",
    "ToolJacobians",
    "Trajectory",
    "TrocarContact",
]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
    elif name in _FLAT_MODULES:
        value = importlib.import_module(_FLAT_MODULES[name])
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # looked up once
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


class _FlatModuleFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Answers `import rcm_jax.sim` (and `from rcm_jax.sim import ...`) of the flat package's
    module names with the layered module itself (`rcm_jax.loop.sim`, the same object); it finds
    nothing else. Sits last on `sys.meta_path`, behind the ordinary finders."""

    def find_spec(self, fullname, path=None, target=None):
        package, _, name = fullname.rpartition(".")
        if package != __name__ or name not in _FLAT_MODULES:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec):
        return None  # a placeholder module, replaced in `exec_module`

    def exec_module(self, module):
        # The import system returns what sys.modules holds once a module has executed, so the
        # old path gets the layered module object (its own __spec__ untouched).
        target = _FLAT_MODULES[module.__name__.rpartition(".")[2]]
        sys.modules[module.__name__] = importlib.import_module(target)


if not any(type(f).__name__ == "_FlatModuleFinder" for f in sys.meta_path):  # once per process
    sys.meta_path.append(_FlatModuleFinder())

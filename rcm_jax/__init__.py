"""rcm_jax: programmable Remote Center of Motion for the KUKA LWR 4+ as batched, differentiable JAX.

Pure functions take the arm parameters first and work on one arm; batch with `jax.vmap`.
"""

# first: XLA reads its flags when it starts
from rcm_jax.apps.runtime import XLA_CPU_FLAG
from rcm_jax.core.dynamics import (
    beta,
    coriolis_matrix,
    coriolis_torque,
    crba,
    forward_dynamics,
    gravity_torque,
    mass_matrix,
    mass_matrix_dot_qd,
    mass_matrix_ne,
    rnea,
)
from rcm_jax.core.kinematics import (
    dh_transform,
    forward_kinematics,
    geometric_jacobian,
    p6_p7,
    p6_p7_jacobians,
)
from rcm_jax.core.params import (
    ArmParams,
    inertia_consistency,
    load_params,
    lwr4plus,
    make_params,
    require_consistent,
)
from rcm_jax.core.rcm import (
    ControlOptions,
    RCMGains,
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
    thesis_gains,
)
from rcm_jax.loop.kinematic_sim import KinematicLog, LambdaSchedule, simulate_kinematic

__version__ = "0.1.0"

__all__ = [
    "XLA_CPU_FLAG",
    "ArmParams",
    "ControlOptions",
    "KinematicLog",
    "LambdaSchedule",
    "RCMGains",
    "RCMTarget",
    "beta",
    "coriolis_matrix",
    "coriolis_torque",
    "crba",
    "dh_transform",
    "forward_dynamics",
    "forward_kinematics",
    "geometric_jacobian",
    "gravity_torque",
    "inertia_consistency",
    "joint_range_cost",
    "load_params",
    "lwr4plus",
    "make_params",
    "mass_matrix",
    "mass_matrix_dot_qd",
    "mass_matrix_ne",
    "p6_p7",
    "p6_p7_jacobians",
    "p6_target",
    "penetration_angle",
    "physically_consistent",
    "pinv_dls",
    "pinv_exact",
    "rcm_control",
    "rcm_jacobian",
    "rcm_jacobian_of",
    "rcm_point",
    "rcm_point_of",
    "require_consistent",
    "rnea",
    "simulate_kinematic",
    "thesis_gains",
]


def __getattr__(name):
    # physically_consistent pulls in optax; import lazily.
    if name == "physically_consistent":
        from rcm_jax.core.identification import physically_consistent

        return physically_consistent
    raise AttributeError(name)

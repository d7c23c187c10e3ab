"""The core: pure functions of one arm, the bottom layer.

Parameters (`params`: ArmParams and their consistency), kinematics, dynamics (RNEA, CRBA,
Coriolis, forward dynamics), the RCM control law (`rcm`), the momentum observer, force profiles
and inertial identification. Every function works on one arm and one time step, under `jit`,
`vmap` and `grad`; no globals, no files (only `params.load_params` reads the package's
parameter table, through `importlib.resources`).

May import: the standard library, NumPy, JAX, optax, and the core's own modules; never
`rcm_jax.loop`, `rcm_jax.apps` or `rcm_jax` itself (tests/test_layers.py checks it).
The curated names are exported by `rcm_jax`; this package re-exports nothing.
"""

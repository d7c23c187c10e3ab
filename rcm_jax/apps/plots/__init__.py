"""Figures (matplotlib): `common` (shared helpers and the kinematic demo's figures), `thesis`
(`rcm-jax reproduce`) and `sweep` (a sweep's result store).

Plot functions take NumPy arrays and a path; no numerics. They never choose matplotlib's
backend (the CLI does: `rcm_jax.apps.runtime.use_headless_matplotlib`).
"""

"""The applications, the top layer: what writes files, draws and sets up the process.

Gain tuning (`tuning`), sweeps and their result store (`sweep`), benchmarks and their
references (`bench`), the thesis experiments (`experiments`, `reproduce`), figures (`plots`),
provenance of result stores, file writing (`files`), the process set-up (`runtime`: XLA flags,
matplotlib backend, matmul precision), several processes (`cluster`), the text progress bars
(`terminal`) and the CLI (`cli`).

May import: anything below (`rcm_jax.core`, `rcm_jax.loop`), the applications' own modules,
and their dependencies (matplotlib, optax, Pinocchio for benchmarks); never `rcm_jax` itself
(tests/test_layers.py checks it). The process-wide settings are functions the CLI calls, never
effects of an import.
"""

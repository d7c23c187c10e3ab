"""XLA flags that rcm_jax sets when it is imported (before XLA starts)."""

import os

# XLA's CPU backend flags that rcm_jax sets (see `_xla_cpu_flags`), and the jaxlib versions they
# were measured with: XLA aborts the process on a flag it does not know, so no other version
# gets them. jaxlib 0.11.2 (the GPU machine's, 2026-12-15) aborts on the first ("Unknown flag in
# XLA_FLAGS") and knows the second; whether 0.11 still needs the second was not measured.
XLA_CPU_FLAGS = (
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_cpu_enable_concurrency_optimized_scheduler=false",
)
XLA_CPU_FLAG = " ".join(XLA_CPU_FLAGS)
_XLA_CPU_FLAG_JAXLIB = ((0, 10), (0, 11))


def _xla_cpu_flags() -> bool:
    """Append `XLA_CPU_FLAGS` to XLA_FLAGS, each unless XLA_FLAGS names it already; nothing if
    RCM_JAX_NO_XLA_FLAGS is set or jaxlib is not a measured version. Measured on jaxlib 0.10.2
    (2-core CPU):

    - With the CPU backend's newer fusion emitters, the MJX step in a `lax.scan` of more than
      one iteration compiled to fusions that recompute their operands many times over: 143 ms
      per control step for 4 members against 0.59 ms without, and the `mjx` rollout ran 680x
      slower.
    - With the concurrency-optimized thunk scheduler, the second call of the `model` rollout of
      1024 members over 100 steps never returned (5 of 5 tries; 3 of 3 ran without it, at the
      same speed).

    XLA reads the flags when it first starts, so they take effect only if rcm_jax is imported
    before any JAX computation has run. Returns whether a flag was added here."""
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("RCM_JAX_NO_XLA_FLAGS"):
        return False
    try:
        from importlib.metadata import version

        jaxlib = tuple(int(x) for x in version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001 - no jaxlib metadata: leave XLA's defaults alone
        return False
    low, high = _XLA_CPU_FLAG_JAXLIB
    if not low <= jaxlib < high:
        return False
    add = [f for f in XLA_CPU_FLAGS if f.split("=")[0] not in flags]
    if not add:
        return False
    os.environ["XLA_FLAGS"] = " ".join([flags, *add]).strip()
    return True


_xla_cpu_flags()

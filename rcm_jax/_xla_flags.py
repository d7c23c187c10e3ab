"""XLA flags that rcm_jax sets when it is imported (before XLA starts)."""

import os

# XLA's CPU backend flag that rcm_jax sets (see `_xla_cpu_flags`) and the jaxlib versions it
# was measured with: XLA aborts the process on a flag it does not know, so no other version
# gets it.
XLA_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
_XLA_CPU_FLAG_JAXLIB = ((0, 10), (0, 12))


def _xla_cpu_flags() -> bool:
    """Turn off the CPU backend's newer fusion emitters, unless XLA_FLAGS names the flag or
    RCM_JAX_NO_XLA_FLAGS is set.

    With them, the MJX step in a `lax.scan` of more than one iteration compiled to fusions that
    recompute their operands many times over: 143 ms per control step for 4 members, against
    0.59 ms without (jaxlib 0.10.2, 2-core CPU), and the `mjx` rollout ran 680x slower. The
    flag is read when XLA first starts, so it takes effect only if rcm_jax is imported before
    any JAX computation has run. Returns whether it was set here."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags or os.environ.get("RCM_JAX_NO_XLA_FLAGS"):
        return False
    try:
        from importlib.metadata import version

        jaxlib = tuple(int(x) for x in version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001 - no jaxlib metadata: leave XLA's defaults alone
        return False
    low, high = _XLA_CPU_FLAG_JAXLIB
    if not low <= jaxlib < high:
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {XLA_CPU_FLAG}".strip()
    return True


_xla_cpu_flags()

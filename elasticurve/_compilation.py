"""Compiler settings that shorten JAX's compile times on CPU.

XLA's CPU backend spends most of its compile time in its fusion emitters; turning them
off (`--xla_cpu_use_fusion_emitters=false`) shortens the first solve of the default scene
by 12-27 % (5.3-5.7 s against 6.5-7.3 s on the 2-core benchmark machine) with unchanged
results and run times (benchmarks/README.md, compile_time.py). XLA reads its flags when the
backend starts, so this must run before the first JAX computation of the process; the
library never does it on import. The CLI, the tests and the benchmarks call it; users
can too, or set XLA_FLAGS themselves.
"""

from __future__ import annotations

import importlib.metadata
import os

FLAG = "--xla_cpu_use_fusion_emitters=false"
# jaxlib releases whose XLA is known to accept the flag (an unknown flag aborts XLA).
_TESTED = ("0.8.", "0.9.", "0.10.")


def use_fast_compilation() -> bool:
    """Add FLAG to XLA_FLAGS if it is safe and still in time; True when it is in effect."""
    import jax._src.xla_bridge as xla_bridge

    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG in flags:
        return True
    try:
        version = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return False
    if not version.startswith(_TESTED) or xla_bridge.backends_are_initialized():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True

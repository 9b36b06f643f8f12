"""JAX's persistent compilation cache for the commands a user runs again and again (``scemos generate``).

The first ``scemos generate`` compiles the planner's decoder, the causal tokenizer decoder and the refiner
(seconds at the paper's sizes on a CPU); with the cache on, a second call in a new process loads the compiled
programs from disk instead. Results are bitwise the same. The cache lives in ``$SCEMOS_COMPILE_CACHE`` when
set, else ``$XDG_CACHE_HOME/scemos_jax/xla`` (``~/.cache/scemos_jax/xla``).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax


def default_compile_cache_dir() -> Path:
    if os.environ.get("SCEMOS_COMPILE_CACHE"):
        return Path(os.environ["SCEMOS_COMPILE_CACHE"]).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "scemos_jax" / "xla"


def enable_compile_cache(path: str | Path | None = None) -> Path:
    """Turns JAX's persistent compilation cache on in ``path`` (default :func:`default_compile_cache_dir`) for
    every program of this process, however fast it compiled; returns the folder. Call before the first jit."""
    from jax.experimental.compilation_cache import compilation_cache

    path = Path(path).expanduser() if path is not None else default_compile_cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    compilation_cache.reset_cache()  # JAX sets its cache up once, at the first compilation: start it afresh
    return path

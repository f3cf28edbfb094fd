"""JAX's persistent compilation cache, on by default for the command line.

The directory is ``$S3G_JAX_CACHE`` or ``~/.cache/s3g_jax/xla``; set ``S3G_JAX_CACHE=off`` to disable.
"""

import os

import jax


def enable(path: str | None = None) -> str | None:
    path = path or os.environ.get("S3G_JAX_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "s3g_jax", "xla")
    if path == "off":
        return None
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path

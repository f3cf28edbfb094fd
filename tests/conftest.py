"""Test-wide settings: persistent compilation cache, a hang watchdog, shared fixtures."""

import faulthandler
import os
import sys

import jax

_CACHE = os.environ.get("S3G_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# A test that hangs (for example inside a batched LAPACK call) fails with a traceback
# instead of eating the CI budget: each test gets at most this many seconds.
_WATCHDOG_S = float(os.environ.get("S3G_TEST_WATCHDOG_S", "900"))


def pytest_runtest_setup(item):
    faulthandler.dump_traceback_later(_WATCHDOG_S, exit=True, file=sys.stderr)


def pytest_runtest_teardown(item, nextitem):
    faulthandler.cancel_dump_traceback_later()

"""Test-wide settings: persistent compilation cache, a hang watchdog, shared fixtures."""

import faulthandler
import os
import shutil
import sys

import jax
import pytest

_CACHE = os.environ.get("S3G_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# A test that hangs (for example inside a batched LAPACK call) fails with a traceback
# instead of eating the CI budget: each test gets at most this many seconds, a slow-marked one
# (a long training run or a compile-heavy equivalence, up to 9 minutes alone on 2 cores with a
# cold cache, twice that on a loaded machine) three times as many.
_WATCHDOG_S = float(os.environ.get("S3G_TEST_WATCHDOG_S", "900"))


# Under pytest-xdist a worker's stderr is lost when the watchdog ends it (the run only says
# "node down"), so each worker keeps the test it is in, and on a timeout every thread's
# traceback, in .pytest_cache/watchdog/<worker>.log: the file is empty between tests, so one
# that is not names the test a worker died in (.ci/run prints such files on a failure).
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
_WATCHDOG_DIR = os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "watchdog")
if _WORKER:
    os.makedirs(_WATCHDOG_DIR, exist_ok=True)
    _WATCHDOG_FILE = open(os.path.join(_WATCHDOG_DIR, f"{_WORKER}.log"), "w")
else:  # the controller (or a run without workers): no file of an earlier run stays
    shutil.rmtree(_WATCHDOG_DIR, ignore_errors=True)
    _WATCHDOG_FILE = sys.stderr


def _set_watchdog_file(text):
    """A worker's watchdog file holds ``text`` alone (nothing to do without workers)."""
    if _WORKER:
        _WATCHDOG_FILE.seek(0)
        _WATCHDOG_FILE.truncate()
        _WATCHDOG_FILE.write(text)
        _WATCHDOG_FILE.flush()


def pytest_runtest_setup(item):
    limit = _WATCHDOG_S * (3 if item.get_closest_marker("slow") else 1)
    _set_watchdog_file(f"in {item.nodeid} (watchdog {limit:.0f} s)\n")
    faulthandler.dump_traceback_later(limit, exit=True, file=_WATCHDOG_FILE)


def pytest_runtest_teardown(item, nextitem):
    faulthandler.cancel_dump_traceback_later()
    _set_watchdog_file("")


# Worker placement (``--dist loadgroup``): every test file is one group, as ``--dist loadfile``
# would make it, except that files sharing session-cached runs are one group, so that those
# runs are built and compiled once, in one worker: test_mdgps's RL run (``rl_run``), used by
# test_s3g and test_methods with test_s3g's configs; the example task's tiny config of
# test_registry, used by test_cli and test_train.
_SHARED = {"test_mdgps": "reacher_rl", "test_s3g": "reacher_rl", "test_methods": "reacher_rl",
           "test_registry": "point_damping", "test_cli": "point_damping", "test_train": "point_damping"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.path.stem
        item.add_marker(pytest.mark.xdist_group(_SHARED.get(module, module)))

"""Your own MDP families, from your own code: every command and method then works on them.

    from s3g_jax import registry

    registry.register_task("point_damping", make_point_damping, config=CONFIG)
    result = methods.run("point_damping", "rl", CONFIG, seed=0)

``factory()`` returns an ``s3g_jax.envs.Task``; ``config`` is the task's
``experiments.ExperimentConfig`` (default: ``default_config(name)``, the library's
default settings for every method). ``config(name)`` is what the command line and
``train.train`` use when no config is given, for the built-in tasks as well.

The command line finds tasks registered in a module or a Python file through
``--import MODULE_OR_FILE`` (or the ``S3G_JAX_IMPORT`` environment variable, a
comma-separated list). Where a task was registered from is recorded in a run's
``config.json``, so ``s3g eval DIR`` and ``s3g render DIR`` find it again.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import inspect
import os
import runpy
from typing import Callable, Dict, List, Optional

from s3g_jax import envs
from s3g_jax.envs.base import Task

_CONFIGS: Dict[str, object] = {}
_SOURCES: Dict[str, str] = {}
_FACTORY_IDS: Dict[str, tuple] = {}
_LOADED: Dict[str, bool] = {}


def _builtin_names():
    import experiments

    return tuple(experiments.TASKS)


def _factory_id(factory) -> tuple:
    code = getattr(factory, "__code__", None)
    filename = os.path.abspath(code.co_filename) if code is not None else None
    return (getattr(factory, "__qualname__", repr(factory)), filename)


def _source_of(factory) -> Optional[str]:
    """A module name or an absolute file path that registers ``factory`` when loaded."""
    module = getattr(factory, "__module__", None)
    if module and module not in ("__main__",) and not module.startswith("<") and not module.startswith("s3g_user_"):
        try:
            if importlib.util.find_spec(module) is not None:
                return module
        except (ImportError, ValueError):
            pass
    try:
        path = inspect.getsourcefile(factory)
    except TypeError:
        path = None
    return os.path.abspath(path) if path and os.path.exists(path) else None


def register_task(name: str, factory: Callable[[], Task], config=None, overwrite: bool = False) -> None:
    """Register the MDP family ``name`` (``factory() -> Task``) with its experiment config.

    Registering the same factory again (a script run twice, a module reloaded) replaces
    the earlier registration; another factory under a taken name needs ``overwrite=True``.
    A built-in task cannot be replaced.
    """
    if not isinstance(name, str) or not name or any(c.isspace() for c in name) or "/" in name:
        raise ValueError(f"task name must be a non-empty string without spaces or '/', got {name!r}")
    if not callable(factory):
        raise TypeError(f"register_task({name!r}, factory): factory must be a callable returning a Task")
    if name in _builtin_names():
        raise ValueError(f"{name!r} is a built-in task and cannot be replaced; choose another name")
    same = _FACTORY_IDS.get(name) == _factory_id(factory)
    if name in envs.names() and not (overwrite or same):
        raise ValueError(f"task {name!r} is already registered; pass overwrite=True to replace it")
    if config is None:
        config = default_config(name)
    else:
        if not hasattr(config, "part") or not dataclasses.is_dataclass(config):
            raise TypeError(f"register_task({name!r}): config must be an experiments.ExperimentConfig, "
                            f"got {type(config).__name__}")
        if getattr(config, "task", name) != name:
            config = dataclasses.replace(config, task=name)
        config.validate()
    envs.register(name, factory, overwrite=True)
    _CONFIGS[name] = config
    _FACTORY_IDS[name] = _factory_id(factory)
    source = _source_of(factory)
    if source is not None:
        _SOURCES[name] = source
    else:
        _SOURCES.pop(name, None)


def unregister_task(name: str) -> None:
    """Remove a task registered with ``register_task``."""
    if name in _builtin_names():
        raise ValueError(f"{name!r} is a built-in task")
    if name not in _CONFIGS:
        raise ValueError(f"task {name!r} was not registered with register_task")
    from s3g_jax.envs import _CACHE, _REGISTRY

    _REGISTRY.pop(name, None)
    _CACHE.pop(name, None)
    for d in (_CONFIGS, _SOURCES, _FACTORY_IDS):
        d.pop(name, None)


def default_config(name: str):
    """The library's default settings for every method (``MDGPSConfig()``, ``IOCConfig()``)."""
    from experiments.base import ExperimentConfig

    from s3g_jax.algo.mdgps import MDGPSConfig
    from s3g_jax.algo.s3g import IOCConfig

    part = MDGPSConfig()
    return ExperimentConfig(task=name, rl=part, s3g=part, regression=part, oracle=part, ioc=IOCConfig())


def names() -> List[str]:
    """Every task name: the built-in ones and those registered here."""
    return envs.names()


def config(name: str):
    """The experiment config of task ``name`` (built-in or registered)."""
    import experiments

    if name in experiments.TASKS:
        return experiments.get(name)
    if name in _CONFIGS:
        return _CONFIGS[name]
    if name in envs.names():  # registered with envs.register directly
        return default_config(name)
    raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(names())}")


def source(name: str) -> Optional[str]:
    """The module or file that registered ``name`` (None for built-in tasks)."""
    return _SOURCES.get(name)


def load(spec: str) -> None:
    """Import a module (``pkg.tasks``) or execute a Python file (``path/tasks.py``) that
    registers tasks. A file is run as a module (its ``if __name__ == "__main__"`` block is
    skipped); each is loaded once."""
    spec = spec.strip()
    if not spec:
        return
    is_file = spec.endswith(".py") or os.sep in spec or os.path.exists(spec)
    key = os.path.abspath(spec) if is_file else spec
    if _LOADED.get(key):
        return
    if is_file:
        if not os.path.exists(spec):
            raise ValueError(f"--import {spec}: no such file")
        stem = os.path.splitext(os.path.basename(spec))[0]
        runpy.run_path(key, run_name=f"s3g_user_{stem}")
    else:
        try:
            importlib.import_module(spec)
        except ImportError as e:
            raise ValueError(f"--import {spec}: cannot import it ({e})") from None
    _LOADED[key] = True


def load_from_env() -> None:
    """Load every module or file named in ``$S3G_JAX_IMPORT`` (comma-separated)."""
    for spec in os.environ.get("S3G_JAX_IMPORT", "").split(","):
        if spec.strip():
            load(spec)


__all__ = ["config", "default_config", "load", "load_from_env", "names", "register_task", "source",
           "unregister_task"]

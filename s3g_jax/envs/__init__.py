"""The paper's four MDP families, and a registry for your own.

    task = s3g_jax.envs.make("reacher_mass")
    params = task.labeled()                     # {"density": [4]}
    state = jax.vmap(task.reset)(params, keys)  # one MDP per row
"""

from __future__ import annotations

from typing import Callable, Dict, List

from s3g_jax.envs.base import EnvState, Task, num_mdps

_REGISTRY: Dict[str, Callable[[], Task]] = {}
_CACHE: Dict[str, Task] = {}


def register(name: str, factory: Callable[[], Task], overwrite: bool = False) -> None:
    """Register a task family under ``name``; ``factory()`` returns the ``Task``."""
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"task {name!r} is already registered; pass overwrite=True to replace it")
    _REGISTRY[name] = factory
    _CACHE.pop(name, None)


def names() -> List[str]:
    """Names of all registered tasks."""
    return list(_REGISTRY)


def factory(name: str) -> Callable[..., Task]:
    """The factory registered under ``name`` (the built-in ones take ``tuned=False`` for the model
    with MuJoCo's default solver settings)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(names())}")
    return _REGISTRY[name]


def make(name: str) -> Task:
    """The task called ``name`` (built once, then shared)."""
    if name not in _CACHE:
        _CACHE[name] = factory(name)()
    return _CACHE[name]


def _builtin() -> None:
    from s3g_jax.envs.cheetah import make_cheetah_jump
    from s3g_jax.envs.obstacle import make_obstacle
    from s3g_jax.envs.reacher import make_reacher_mass, make_reacher_vision

    register("obstacle", make_obstacle)
    register("reacher_mass", make_reacher_mass)
    register("reacher_vision", make_reacher_vision)
    register("cheetah_jump", make_cheetah_jump)


_builtin()

__all__ = ["EnvState", "Task", "factory", "make", "names", "register"]

"""Experiment configs: one module per task with the paper's values (``CONFIG``)."""

import importlib

from experiments.base import ExperimentConfig, RegressionConfig

TASKS = ("obstacle", "reacher_mass", "reacher_vision", "cheetah_jump")


def get(task: str) -> ExperimentConfig:
    """The config of a built-in task."""
    if task not in TASKS:
        raise ValueError(f"no experiment config for task {task!r}; known: {', '.join(TASKS)}")
    return importlib.import_module(f"experiments.{task}").CONFIG


__all__ = ["ExperimentConfig", "RegressionConfig", "TASKS", "get"]

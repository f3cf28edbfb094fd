"""The experiment config: one dataclass per task, holding every method's settings.

Each task module (``obstacle.py``, ``reacher_mass.py``, ``reacher_vision.py``,
``cheetah_jump.py``) defines ``CONFIG``, an ``ExperimentConfig`` with the paper's values
where the paper gives them (Table 2 sample budgets) and the original code's otherwise;
comments name the source of each value ("ref 2.2" = the reference notes on the original
code, section 2.2; "Table 2" = the paper's).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

from s3g_jax.algo.mdgps import MDGPSConfig
from s3g_jax.algo.s3g import IOCConfig, keep_best_refused


@dataclasses.dataclass(frozen=True)
class RegressionConfig:
    """The reward-regression baseline's fit (ref 4.12)."""

    iterations: int = 5000
    batch_size: int = 10
    learning_rate: float = 1e-3
    label_scale: float = 1.0  # the original regressed onto a scaled true cost (ref 2.2: x1000)

    def validate(self) -> "RegressionConfig":
        if self.iterations < 1 or self.batch_size < 1:
            raise ValueError("config fields 'iterations' and 'batch_size' of 'regression_fit' must be >= 1")
        if self.learning_rate <= 0 or self.label_scale <= 0:
            raise ValueError("config fields 'learning_rate' and 'label_scale' of 'regression_fit' must be > 0")
        return self


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Everything one task's four methods need.

    rl: MDGPS in the labeled MDPs with the true cost (the RL policy).
    s3g: the policy update of S3G in the unlabeled MDPs; ioc: its reward update.
    regression: the policy update in the unlabeled MDPs with the regressed, frozen cost.
    oracle: MDGPS with the true cost in the unlabeled MDPs.
    num_demos: RL rollouts per labeled MDP for D_piRL (kept if successful).
    init_from_rl: S3G, regression and oracle start from the RL controller (paper 5.1, cheetah).
    eval_rollouts: noisy rollouts per test MDP in the evaluation (with eval_noise).
    eval_noise: evaluate with the policy's exploration noise instead of its mean.
    """

    task: str
    rl: MDGPSConfig
    s3g: MDGPSConfig
    regression: MDGPSConfig
    oracle: MDGPSConfig
    ioc: IOCConfig
    regression_fit: RegressionConfig = RegressionConfig()
    num_demos: int = 10
    init_from_rl: bool = False
    eval_rollouts: int = 10
    eval_noise: bool = False  # False: evaluate the policy's mean; True: noisy rollouts (the original)
    backend: Optional[str] = None  # overrides every part's physics backend when set

    def validate(self) -> "ExperimentConfig":
        for part in (self.rl, self.s3g, self.regression, self.oracle):
            part.validate()
        self.ioc.validate()
        self.regression_fit.validate()
        if self.s3g.keep_best:
            raise keep_best_refused("s3g.keep_best")
        if self.num_demos < 1:
            raise ValueError(f"config field 'num_demos': must be >= 1 (got {self.num_demos!r})")
        if self.eval_rollouts < 1:
            raise ValueError(f"config field 'eval_rollouts': must be >= 1 (got {self.eval_rollouts!r})")
        return self

    def part(self, method: str) -> MDGPSConfig:
        cfg = {"rl": self.rl, "s3g": self.s3g, "regression": self.regression, "oracle": self.oracle}[method]
        if self.backend is not None:
            cfg = dataclasses.replace(cfg, backend=self.backend)
        return cfg

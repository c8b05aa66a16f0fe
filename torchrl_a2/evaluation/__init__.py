"""Policies run on fixed-seed episodes of the platform and scored (R, reward):
:func:`evaluate` (:mod:`~torchrl_a2.evaluation.episodes`), and the evaluation stage's comparison of
every policy on the same episodes (:mod:`~torchrl_a2.evaluation.comparison`).

Examples:
    >>> from torchrl_a2.controllers import DisturbanceObserverPD
    >>> from torchrl_a2.envs import PlatformConfig
    >>> res = evaluate(DisturbanceObserverPD(), PlatformConfig(), episodes=4, seed=0)
    >>> res.regulation_error.shape
    torch.Size([4])
"""
from .episodes import (EvaluationResult, evaluate, evaluation_episodes, make_policy_env, regulation_error,
                       regulation_window, state_trajectory)

__all__ = ["EvaluationResult", "evaluate", "evaluation_episodes", "regulation_error", "regulation_window",
           "make_policy_env", "state_trajectory"]

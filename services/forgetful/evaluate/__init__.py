"""The evaluation protocol shared by every estimator, deletion strategy and seed: J*, J_pi, the gaps."""

from .gaps import mean_gap, normalised_gap, robustness_gap
from .protocol import baseline_protocol, evaluate_protocol, evaluate_run, score_sets
from .providers import (ContextProvider, DefaultContext, TrueContext, default_context_factory,
                        true_context_factory)
from .returns import (EvalConfig, RandomPolicy, default_baseline, episode_seed, evaluate_returns, evaluate_sets,
                      random_returns, true_returns)

__all__ = [
    "ContextProvider", "DefaultContext", "EvalConfig", "RandomPolicy", "TrueContext", "baseline_protocol",
    "default_baseline", "default_context_factory", "episode_seed", "evaluate_protocol", "evaluate_run", "score_sets", "evaluate_returns", "evaluate_sets",
    "mean_gap", "normalised_gap", "random_returns", "robustness_gap", "true_context_factory", "true_returns",
]

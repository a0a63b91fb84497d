"""An estimator in the loop: batched context estimates for N running episodes.

Implements the evaluation layer's ``ContextProvider`` protocol (``reset`` / ``estimate`` /
``observe``). Recurrent state is carried step by step and zeroed for every slot that starts an
episode, as is the history window.
"""

from __future__ import annotations

import numpy as np
import torch

from ..inference import MLPForward
from .features import HistoryLayout, OnlineHistory
from .models import MLPEstimator, RecurrentEstimator


class EstimatorProvider:
    """Context estimates (normalised, (N, F)) from ``model`` for N env slots."""

    def __init__(self, model: torch.nn.Module, layout: HistoryLayout, n: int):
        self.model = model.eval()
        self.layout = layout
        self.n = n
        self.history = OnlineHistory(layout, n)
        self.recurrent = isinstance(model, RecurrentEstimator)
        self._state = model.initial_state(n) if self.recurrent else None
        # the MLPs run through MLPForward: the same outputs without the per-layer module overhead
        self._forward = MLPForward.of(model.net) if isinstance(model, MLPEstimator) else None

    def reset(self, mask: np.ndarray, obs: np.ndarray | None = None) -> None:
        mask = np.asarray(mask, bool)
        self.history.reset(mask)
        if self.recurrent and mask.any():
            m = torch.from_numpy(mask)
            if isinstance(self._state, tuple):
                self._state = tuple(s.masked_fill(m[None, :, None], 0.0) for s in self._state)
            else:
                self._state = self._state.masked_fill(m[None, :, None], 0.0)

    def estimate(self, obs: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(self.history.features(obs))
        if self._forward is not None:
            return self._forward(x).numpy()
        with torch.no_grad():  # the recurrent state is carried between calls: no inference tensors
            if self.recurrent:
                y, self._state = self.model.step(x, self._state)
            else:
                y = self.model(x)
        return y.numpy()

    def observe(self, actions: np.ndarray) -> None:
        self.history.push(actions)

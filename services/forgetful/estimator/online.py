"""An estimator in the loop: batched context estimates for N running episodes.

Implements the evaluation layer's ``ContextProvider`` protocol (``reset`` / ``estimate`` /
``observe``). Recurrent state is carried step by step and zeroed for every slot that starts an
episode, as is the history window. ``estimate(obs, rows)`` runs the networks on the slots whose
estimate is used only (an evaluation's still-running episodes), with the same outputs for them.
"""

from __future__ import annotations

import numpy as np
import torch

from ..inference import MLPForward
from .features import HistoryLayout, OnlineHistory
from .models import MLPEstimator, RecurrentEstimator

#: the fewest rows a subset estimate runs on: products of 1-3 rows take another kernel, whose sums
#: round differently from the batch's (measured: a row's outputs are the same to the bit in batches
#: of 4 to 1,000 rows, and differ for 1-3), so a smaller subset is padded with other slots' rows
MIN_ROWS = 4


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

    def estimate(self, obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Estimates (N, F) for every slot, or (len(rows), F) for the sorted slots ``rows`` only.

        With ``rows``, the other slots' recurrent state is not carried on (their estimates are not
        used until they :meth:`reset`), but their history window still is (:meth:`observe`).
        """
        if rows is None or len(rows) == self.n:
            return self._run(torch.from_numpy(self.history.features(obs)), None)
        rows = np.asarray(rows, dtype=np.int64)
        used = rows
        if len(rows) < min(MIN_ROWS, self.n):  # pad with the first other slots (their outputs dropped)
            others = np.setdiff1d(np.arange(self.n), rows, assume_unique=True)
            used = np.union1d(rows, others[:MIN_ROWS - len(rows)])
        y = self._run(torch.from_numpy(self.history.features(obs, used)), torch.from_numpy(used))
        return y if used is rows else y[np.searchsorted(used, rows)]

    def _run(self, x: torch.Tensor, rows: torch.Tensor | None) -> np.ndarray:
        if self._forward is not None:
            return self._forward(x).numpy()
        with torch.no_grad():  # the recurrent state is carried between calls: no inference tensors
            if not self.recurrent:
                return self.model(x).numpy()
            if rows is None:
                y, self._state = self.model.step(x, self._state)
                return y.numpy()
            if isinstance(self._state, tuple):
                y, new = self.model.step(x, tuple(s[:, rows] for s in self._state))
                for old, carried in zip(self._state, new):
                    old[:, rows] = carried
            else:
                y, new = self.model.step(x, self._state[:, rows])
                self._state[:, rows] = new
        return y.numpy()

    def observe(self, actions: np.ndarray) -> None:
        self.history.push(actions)

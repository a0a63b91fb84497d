"""History features: what the estimator reads at step t.

Layout of one feature vector (``input_dim = k * (obs_dim + act_dim) + obs_dim``)::

    [s_{t-k}, a_{t-k}, s_{t-k+1}, a_{t-k+1}, ..., s_{t-1}, a_{t-1}, s_t]

Pairs before the episode start are zeros. Discrete actions are one-hot encoded (``act_dim`` is
then the number of actions). The same function builds training inputs from a stored trajectory
and, through :class:`OnlineHistory`, the inputs of a batch of running episodes, so the two can
never disagree (a test checks that they match step by step).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HistoryLayout:
    """Shapes of the estimator input.

    Attributes:
        obs_dim: length of one (flat) observation.
        act_dim: length of one encoded action (number of actions when discrete).
        k: number of past state-action pairs in the window.
        discrete: whether actions are integers to be one-hot encoded.
    """

    obs_dim: int
    act_dim: int
    k: int
    discrete: bool

    def __post_init__(self) -> None:
        if self.k < 0:
            raise ValueError(f"history length k must be >= 0, got {self.k}")

    @property
    def input_dim(self) -> int:
        return self.k * (self.obs_dim + self.act_dim) + self.obs_dim

    def encode_actions(self, actions: np.ndarray) -> np.ndarray:
        a = np.asarray(actions)
        if self.discrete:
            out = np.zeros((a.shape[0], self.act_dim), dtype=np.float32)
            out[np.arange(a.shape[0]), a.reshape(-1).astype(np.int64)] = 1.0
            return out
        return a.reshape(a.shape[0], self.act_dim).astype(np.float32)

    def as_dict(self) -> dict:
        return {"obs_dim": self.obs_dim, "act_dim": self.act_dim, "k": self.k, "discrete": self.discrete}


def trajectory_features(layout: HistoryLayout, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Inputs (T, input_dim) for the T acting steps of one trajectory (``observations`` has T+1 rows)."""
    T = int(np.asarray(actions).shape[0])
    obs = np.asarray(observations, dtype=np.float32).reshape(-1, layout.obs_dim)[:T]
    acts = layout.encode_actions(np.asarray(actions)) if T else np.zeros((0, layout.act_dim), np.float32)
    pair = layout.obs_dim + layout.act_dim
    k = layout.k
    # pairs[t] = (s_t, a_t), with k zero rows in front for the padding before the episode start
    pairs = np.zeros((T + k, pair), dtype=np.float32)
    pairs[k:, : layout.obs_dim] = obs
    pairs[k:, layout.obs_dim:] = acts
    out = np.empty((T, layout.input_dim), dtype=np.float32)
    for j in range(k):  # window slot j holds pair t-k+j, i.e. padded row t+j
        out[:, j * pair:(j + 1) * pair] = pairs[j:j + T]
    out[:, k * pair:] = obs
    return out


class OnlineHistory:
    """The same features for N running episodes, updated one step at a time.

    Call :meth:`reset` for slots that start an episode, :meth:`features` with the current
    observations to get the inputs, then :meth:`push` with the actions taken.
    """

    def __init__(self, layout: HistoryLayout, n: int):
        self.layout = layout
        self.n = n
        self._window = np.zeros((n, layout.k * (layout.obs_dim + layout.act_dim)), dtype=np.float32)
        self._obs = np.zeros((n, layout.obs_dim), dtype=np.float32)

    def reset(self, mask: np.ndarray) -> None:
        self._window[np.asarray(mask, bool)] = 0.0

    def features(self, obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """The inputs of every slot, or of the slots ``rows`` only; ``obs`` holds every slot's."""
        self._obs = np.asarray(obs, dtype=np.float32).reshape(self.n, self.layout.obs_dim)
        if rows is None:
            return np.concatenate([self._window, self._obs], axis=1)
        return np.concatenate([self._window[rows], self._obs[rows]], axis=1)

    def push(self, actions: np.ndarray) -> None:
        """Record (s_t, a_t) for every slot, s_t being the observation last given to :meth:`features`."""
        if self.layout.k == 0:
            return
        pair = self.layout.obs_dim + self.layout.act_dim
        self._window[:, :-pair] = self._window[:, pair:]
        self._window[:, -pair:-self.layout.act_dim or None] = self._obs
        self._window[:, -self.layout.act_dim:] = self.layout.encode_actions(actions)

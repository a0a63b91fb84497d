"""One round of estimator training: split, minibatch SGD with early stopping, best-by-validation kept.

Plain PyTorch; no Ray and no Redis here (the learner feeds it trajectories from the store).
Targets are normalised contexts (value / feature norm). Padded steps of recurrent batches carry
zero weight in the loss. The model is warm-started by the caller (it passes the same module every
round); the optimiser is created anew each round, as in the reference implementation.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from .features import HistoryLayout, trajectory_features


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one round of estimator training.

    Attributes:
        lr: Adam learning rate.
        batch_size: windows per minibatch for MLPs; trajectories per minibatch for recurrent models.
        max_epochs: upper bound on passes over the training split.
        min_epochs: epochs always run before early stopping may end the round.
        patience: epochs without a new best validation loss before stopping.
        val_fraction: share of trajectories held out for validation (chosen by a hash of the run
            seed and the trajectory id, so a trajectory stays on its side of the split across rounds).
        seed: seeds the minibatch order.
    """

    lr: float = 1e-3
    batch_size: int = 64
    max_epochs: int = 10
    min_epochs: int = 2
    patience: int = 3
    val_fraction: float = 0.2
    seed: int = 0

    @staticmethod
    def for_arch(arch: str, **overrides) -> "TrainConfig":
        base = (dict(batch_size=4, max_epochs=20, min_epochs=5, patience=3) if arch in ("lstm", "gru")
                else dict(batch_size=64, max_epochs=10, min_epochs=2, patience=3))
        base.update(overrides)
        return TrainConfig(**base)


@dataclass
class TrainReport:
    """What one round of training did (losses are mean squared errors on normalised contexts)."""

    train_loss: float
    val_loss: float | None
    val_loss_predict_mean: float | None
    epochs: int
    train_samples: int
    val_samples: int
    samples_processed: int
    seconds: float
    history: list[dict] = field(default_factory=list)

    @property
    def samples_per_second(self) -> float:
        return self.samples_processed / self.seconds if self.seconds > 0 else 0.0


def is_validation(traj_id: str, seed: int, fraction: float) -> bool:
    if fraction <= 0:
        return False
    h = hashlib.blake2b(f"{seed}:{traj_id}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") / 2**64 < fraction


@dataclass
class Example:
    """One trajectory's inputs (T, D) and its target (F,)."""

    x: np.ndarray
    y: np.ndarray


def make_example(layout: HistoryLayout, observations: np.ndarray, actions: np.ndarray,
                 target: np.ndarray) -> Example:
    return Example(trajectory_features(layout, observations, actions), np.asarray(target, np.float32))


def _stack_windows(examples: Sequence[Example]) -> tuple[torch.Tensor, torch.Tensor]:
    xs = [e.x for e in examples if len(e.x)]
    ys = [np.broadcast_to(e.y, (len(e.x), e.y.shape[0])) for e in examples if len(e.x)]
    return torch.from_numpy(np.concatenate(xs)), torch.from_numpy(np.ascontiguousarray(np.concatenate(ys)))


def _pad(examples: Sequence[Example]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    T = max(len(e.x) for e in examples)
    D = examples[0].x.shape[1]
    x = np.zeros((len(examples), T, D), np.float32)
    m = np.zeros((len(examples), T), np.float32)
    for i, e in enumerate(examples):
        x[i, : len(e.x)] = e.x
        m[i, : len(e.x)] = 1.0
    y = np.stack([e.y for e in examples])
    return torch.from_numpy(x), torch.from_numpy(y), torch.from_numpy(m)


def train_round(model: nn.Module, recurrent: bool, train: Sequence[Example], val: Sequence[Example],
                cfg: TrainConfig, round_seed: int,
                on_epoch: Callable[[int, nn.Module, float, float | None], None] | None = None) -> TrainReport:
    """Train ``model`` in place on ``train``; keep the weights with the best validation loss.

    With no validation examples, the final weights are kept and ``val_loss`` is None.
    """
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(int(round_seed) & 0x7FFFFFFF)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    train = [e for e in train if len(e.x)]
    val = [e for e in val if len(e.x)]
    if not train:
        raise ValueError("no training data: the store holds no trajectory on the training side of the split")
    n_train = sum(len(e.x) for e in train)
    n_val = sum(len(e.x) for e in val)

    if recurrent:
        val_batches = [_pad(val[i:i + 64]) for i in range(0, len(val), 64)]
    else:
        X, Y = _stack_windows(train)
        val_xy = _stack_windows(val) if val else None

    def val_loss() -> float | None:
        if not val:
            return None
        model.eval()
        with torch.no_grad():
            if recurrent:
                tot, cnt = 0.0, 0.0
                for x, y, m in val_batches:
                    se = ((model(x) - y[:, None, :]) ** 2).mean(-1)
                    tot += float((se * m).sum())
                    cnt += float(m.sum())
                out = tot / cnt
            else:
                vx, vy = val_xy
                out = float(((model(vx) - vy) ** 2).mean())
        model.train()
        return out

    # predict-the-mean reference on the validation split (window-weighted)
    mean_ref = None
    if val:
        ty = np.concatenate([np.broadcast_to(e.y, (len(e.x), e.y.shape[0])) for e in train])
        vy_np = np.concatenate([np.broadcast_to(e.y, (len(e.x), e.y.shape[0])) for e in val])
        mean_ref = float(((vy_np - ty.mean(0)) ** 2).mean())

    best = val_loss()
    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    bad_epochs = 0
    processed = 0
    history: list[dict] = []
    train_loss = float("nan")
    model.train()
    epoch = 0
    for epoch in range(1, cfg.max_epochs + 1):
        tot, cnt = 0.0, 0
        if recurrent:
            order = torch.randperm(len(train), generator=gen).tolist()
            for i in range(0, len(order), cfg.batch_size):
                x, y, m = _pad([train[j] for j in order[i:i + cfg.batch_size]])
                se = ((model(x) - y[:, None, :]) ** 2).mean(-1)
                loss = (se * m).sum() / m.sum()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                w = int(m.sum())
                tot += loss.item() * w
                cnt += w
        else:
            perm = torch.randperm(X.shape[0], generator=gen)
            for i in range(0, X.shape[0], cfg.batch_size):
                idx = perm[i:i + cfg.batch_size]
                loss = nn.functional.mse_loss(model(X[idx]), Y[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                tot += loss.item() * len(idx)
                cnt += len(idx)
        processed += cnt
        train_loss = tot / max(cnt, 1)
        vl = val_loss()
        history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": vl})
        if on_epoch is not None:
            on_epoch(epoch, model, train_loss, vl)
        if vl is None:
            best_state = None
            continue
        if best is None or vl < best:
            best, bad_epochs = vl, 0
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            bad_epochs += 1
            if epoch >= cfg.min_epochs and bad_epochs >= cfg.patience:
                break
    if best_state is not None:
        model.load_state_dict(best_state)
    return TrainReport(train_loss=train_loss, val_loss=best, val_loss_predict_mean=mean_ref, epochs=epoch,
                       train_samples=n_train, val_samples=n_val, samples_processed=processed,
                       seconds=time.perf_counter() - t0, history=history)

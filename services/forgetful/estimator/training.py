"""One round of estimator training under a declared protocol, and the loss of an estimator on data.

Plain PyTorch; no Ray and no Redis here (the learner feeds it trajectories from the store).
Targets are normalised contexts (value / feature norm). Padded steps of recurrent batches carry
zero weight in the loss. The model is warm-started by the caller (it passes the same module every
round); the optimiser is created anew each round, as in the reference implementation.

Two ways to spend a round's training (:class:`TrainConfig` ``steps``):

- a fixed number of gradient steps (``steps > 0``): minibatches are cut from reshuffled passes
  over the training set (consecutive permutations joined, so every step has a full batch), and
  the final weights are kept. The amount of training is then the same whatever the store holds,
  which is what a comparison across alphas and deletion strategies needs.
- epochs with early stopping (``steps == 0``): passes over the training split until the
  validation loss stops improving; the weights of the best epoch are kept (the round's starting
  weights do not compete: a round always ends on weights it trained).

The protocols of a run (``fixed-steps``, ``authors``, ``early-stopping``) are built from these by
:meth:`TrainConfig.for_run` (in :mod:`forgetful.estimator.protocol`, which imports no torch).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from .features import HistoryLayout, trajectory_features
# the protocols' settings live in a torch-free module; imported here too, as before
from .protocol import DEFAULT_STEPS, PROTOCOL_BATCH, PROTOCOLS, TrainConfig, is_validation  # noqa: F401


@dataclass
class TrainReport:
    """What one round of training did (losses are mean squared errors on normalised contexts)."""

    train_loss: float
    val_loss: float | None
    val_loss_predict_mean: float | None
    epochs: int | None
    train_samples: int
    val_samples: int
    samples_processed: int
    seconds: float
    gradient_steps: int = 0
    history: list[dict] = field(default_factory=list)
    backend: str = "eager"
    """Which trainer ran the steps: ``jax`` (compiled) or ``eager`` (estimator/fused.py)."""

    @property
    def samples_per_second(self) -> float:
        return self.samples_processed / self.seconds if self.seconds > 0 else 0.0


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


def loss_on(model: nn.Module, recurrent: bool, examples: Sequence[Example], chunk: int = 8192) -> float | None:
    """Mean squared error of ``model`` on ``examples``: over every step (window) and feature.

    The same definition as the training loss: an MLP scores each window, a recurrent model each
    step of a trajectory run from a zero state. None for no examples.
    """
    examples = [e for e in examples if len(e.x)]
    if not examples:
        return None
    was_training = model.training
    model.eval()
    tot, cnt = 0.0, 0
    with torch.no_grad():
        if recurrent:
            for i in range(0, len(examples), 64):
                x, y, m = _pad(examples[i:i + 64])
                se = ((model(x) - y[:, None, :]) ** 2).mean(-1)
                tot += float((se.double() * m).sum())
                cnt += int(m.sum())
        else:
            X, Y = _stack_windows(examples)
            for i in range(0, X.shape[0], chunk):
                se = ((model(X[i:i + chunk]) - Y[i:i + chunk]) ** 2).mean(-1)
                tot += float(se.double().sum())
                cnt += int(se.shape[0])
    model.train(was_training)
    return tot / cnt


def step_batches(n: int, batch_size: int, steps: int, gen: torch.Generator) -> torch.Tensor:
    """``(steps, batch)`` indices into ``n`` items: consecutive seeded permutations, cut in order.

    Every item is used once per pass; a batch that straddles two passes takes the end of one and
    the start of the next, so every step has exactly ``batch_size`` items (with fewer items than
    a batch, items repeat within it).
    """
    need = steps * batch_size
    perms = [torch.randperm(n, generator=gen) for _ in range(-(-need // n))]
    return torch.cat(perms)[:need].view(steps, batch_size)


def weighted_batches(weights: torch.Tensor, batch_size: int, steps: int, gen: torch.Generator) -> torch.Tensor:
    """``(steps, batch)`` indices drawn with replacement, each item with probability proportional to its weight."""
    return torch.multinomial(weights, steps * batch_size, replacement=True, generator=gen).view(steps, batch_size)


def _mean_reference(train: Sequence[Example], val: Sequence[Example]) -> float | None:
    """The loss of predicting the training targets' mean on the validation split (window-weighted)."""
    if not val:
        return None
    ty = np.concatenate([np.broadcast_to(e.y, (len(e.x), e.y.shape[0])) for e in train])
    vy = np.concatenate([np.broadcast_to(e.y, (len(e.x), e.y.shape[0])) for e in val])
    return float(((vy - ty.mean(0)) ** 2).mean())


def train_round(model: nn.Module, recurrent: bool, train: Sequence[Example], val: Sequence[Example],
                cfg: TrainConfig, round_seed: int,
                on_epoch: Callable[[int, nn.Module, float, float | None], None] | None = None,
                weights: Sequence[float] | None = None) -> TrainReport:
    """Train ``model`` in place on ``train`` as ``cfg`` says (fixed steps, or epochs with early stopping).

    With early stopping the weights of the best validation epoch are kept; with no validation
    examples (or fixed steps) the final weights are kept and ``val_loss`` is the final weights'
    loss on ``val`` (None when it is empty). ``weights`` (one per training example, the
    age-weighted rule) makes minibatches draws with replacement in proportion to them (an MLP's
    windows carry their trajectory's weight) instead of passes over the data; an epoch is then as
    many draws as there are items.
    """
    from .fused import make_trainer

    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(int(round_seed) & 0x7FFFFFFF)
    train_all = list(train)
    if weights is not None and len(weights) != len(train_all):
        raise ValueError(f"{len(weights)} weights for {len(train_all)} training examples")
    train = [e for e in train if len(e.x)]
    val = [e for e in val if len(e.x)]
    if not train:
        raise ValueError("no training data: the store holds no trajectory on the training side of the split")
    n_train = sum(len(e.x) for e in train)
    n_val = sum(len(e.x) for e in val)
    # the minibatch steps run in a trainer (compiled where JAX is there, else the eager loop): the
    # same minibatches, losses and Adam as torch's loop (estimator/fused.py)
    trainer = make_trainer(model, recurrent, cfg.lr, cfg.backend)
    if recurrent:
        xs, ys, ms = (t.numpy() for t in _pad(train))
        step_weight = ms.sum(1)  # a trajectory's share of a step's loss: its real steps
    else:
        X, Y = _stack_windows(train)
        Xn, Yn = X.numpy(), Y.numpy()

    mean_ref = _mean_reference(train, val)

    def run(batches: list[np.ndarray]) -> tuple[float, int]:
        """Adam steps over ``batches``; (sum of loss x samples, samples), window- or step-weighted."""
        losses = trainer.run_seq(xs, ys, ms, batches) if recurrent else trainer.run_mlp(Xn, Yn, batches)
        w = np.array([step_weight[b].sum() if recurrent else len(b) for b in batches], np.float64)
        return float((losses * w).sum()), int(w.sum())

    model.train()
    history: list[dict] = []
    n_items = len(train) if recurrent else X.shape[0]
    item_w = None
    if weights is not None:
        w = np.asarray([wi for wi, e in zip(weights, train_all) if len(e.x)], np.float64)
        item_w = torch.from_numpy(w if recurrent else np.repeat(w, [len(e.x) for e in train]))

    def batches(steps: int) -> torch.Tensor:
        if item_w is not None:
            return weighted_batches(item_w, cfg.batch_size, steps, gen)
        return step_batches(n_items, cfg.batch_size, steps, gen)

    if cfg.steps > 0:
        tot, cnt = run(list(batches(cfg.steps).numpy()))
        trainer.write_back()
        train_loss = tot / max(cnt, 1)
        vl = loss_on(model, recurrent, val)
        return TrainReport(train_loss=train_loss, val_loss=vl, val_loss_predict_mean=mean_ref, epochs=None,
                           train_samples=n_train, val_samples=n_val, samples_processed=cnt,
                           seconds=time.perf_counter() - t0, gradient_steps=cfg.steps, history=history,
                           backend=trainer.backend)

    best: float | None = None
    best_state = None
    bad_epochs = 0
    processed = 0
    steps_taken = 0
    train_loss = float("nan")
    epoch = 0
    for epoch in range(1, cfg.max_epochs + 1):
        perm = torch.randperm(n_items, generator=gen) if item_w is None else \
            weighted_batches(item_w, n_items, 1, gen)[0]
        epoch_batches = [perm[i:i + cfg.batch_size].numpy() for i in range(0, n_items, cfg.batch_size)]
        tot, cnt = run(epoch_batches)
        trainer.write_back()
        steps_taken += len(epoch_batches)
        processed += cnt
        train_loss = tot / max(cnt, 1)
        vl = loss_on(model, recurrent, val)
        history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": vl})
        if on_epoch is not None:
            on_epoch(epoch, model, train_loss, vl)
        if vl is None:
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
                       seconds=time.perf_counter() - t0, gradient_steps=steps_taken, history=history,
                       backend=trainer.backend)


def train_rounds_together(models: Sequence[nn.Module], recurrent: bool, trains: Sequence[Sequence[Example]],
                          vals: Sequence[Sequence[Example]], cfg: TrainConfig, round_seed: int) -> list[TrainReport]:
    """``train_round(models[k], recurrent, trains[k], vals[k], cfg, round_seed)`` for every k, the
    models of one architecture trained together where that gives the same steps.

    Under a fixed number of steps (``cfg.steps > 0``) with the compiled backend every model takes
    the same number of steps, so all of them run in one compiled call per chunk
    (:class:`~forgetful.estimator.fused.GroupTrainer`); each model draws its own minibatches from
    its own generator seeded by ``round_seed``, exactly as its own ``train_round`` would, and
    ends on the same weights and losses within float tolerance (tests/test_fused_training.py).
    Otherwise (epochs with early stopping, whose step counts differ by model, or the eager
    backend) each model is trained by its own ``train_round``.
    """
    from .fused import GroupTrainer, jax_available

    if len(models) != len(trains) or len(models) != len(vals):
        raise ValueError(f"{len(models)} models for {len(trains)} training and {len(vals)} validation sets")
    trains = [[e for e in t if len(e.x)] for t in trains]
    vals = [[e for e in v if len(e.x)] for v in vals]
    if any(not t for t in trains):
        raise ValueError("no training data: the store holds no trajectory on the training side of the split")
    if (len(models) < 2 or cfg.steps <= 0 or cfg.backend == "eager"
            or (cfg.backend == "auto" and not jax_available())):
        return [train_round(m, recurrent, t, v, cfg, round_seed=round_seed) for m, t, v in zip(models, trains, vals)]
    t0 = time.perf_counter()
    group = GroupTrainer(list(models), recurrent, cfg.lr)
    data, batches, step_w = [], [], []
    for train in trains:
        gen = torch.Generator().manual_seed(int(round_seed) & 0x7FFFFFFF)  # as train_round seeds it
        if recurrent:
            x, y, m = (t.numpy() for t in _pad(train))
            data.append((x, y, m))
            b = step_batches(len(train), cfg.batch_size, cfg.steps, gen).numpy()
            step_w.append(m.sum(1)[b].sum(1).astype(np.float64))
        else:
            X, Y = _stack_windows(train)
            data.append((X.numpy(), Y.numpy()))
            b = step_batches(X.shape[0], cfg.batch_size, cfg.steps, gen).numpy()
            step_w.append(np.full(len(b), b.shape[1], np.float64))
        batches.append(b)
    losses = group.run_seq(data, batches) if recurrent else group.run_mlp(data, batches)
    group.write_back()
    seconds = time.perf_counter() - t0
    reports = []
    for k, (model, train, val) in enumerate(zip(models, trains, vals)):
        cnt = int(step_w[k].sum())
        reports.append(TrainReport(
            train_loss=float((losses[k] * step_w[k]).sum()) / max(cnt, 1), val_loss=loss_on(model, recurrent, val),
            val_loss_predict_mean=_mean_reference(train, val), epochs=None,
            train_samples=sum(len(e.x) for e in train), val_samples=sum(len(e.x) for e in val),
            samples_processed=cnt, seconds=seconds, gradient_steps=cfg.steps, backend=group.backend))
    return reports

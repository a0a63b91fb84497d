"""The declared training protocols of a run, and the settings of one round of estimator training.

Torch-free, so that the command line checks a run's protocol flags (and prints its help) without
importing PyTorch; the training itself is in :mod:`forgetful.estimator.training`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from ..errors import ForgetfulError

#: Training protocols of a run (``RunConfig.train_protocol``).
PROTOCOLS = ("fixed-steps", "authors", "early-stopping")
#: Default gradient steps per round under ``fixed-steps``: the authors' MLP protocol (200
#: iterations of batch 64) for the MLPs; for LSTM/GRU what the authors' early stopping typically
#: ran (20 to 50 epochs of about 40 batches of 2 trajectories: 800-2,000 steps).
DEFAULT_STEPS = {"mlp": 200, "recurrent": 1000}
#: Minibatch size per protocol family: windows for MLPs, trajectories for recurrent models.
PROTOCOL_BATCH = {"mlp": 64, "recurrent": 2}


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one round of estimator training.

    Attributes:
        lr: Adam learning rate.
        batch_size: windows per minibatch for MLPs; trajectories per minibatch for recurrent models.
        steps: gradient steps per round; 0 means epochs with early stopping instead.
        max_epochs: upper bound on passes over the training split (epochs only).
        min_epochs: epochs always run before early stopping may end the round (epochs only).
        patience: epochs without a new best validation loss before stopping (epochs only).
        val_fraction: share of trajectories held out for validation (chosen by a hash of the run
            seed and the trajectory id, so a trajectory stays on its side of the split across rounds).
        val_scope: which trajectories the split draws from: ``all`` stored ones, or only the
            ``new`` ones of the round being trained (the authors' recurrent protocol).
        protocol: the run protocol these settings implement (recorded, not interpreted here).
        backend: who runs the minibatch steps: ``auto`` (compiled JAX where it imports, else the
            eager PyTorch loop), ``jax`` or ``eager``; the same steps and numbers within float
            tolerance either way (tests/test_fused_training.py).
        seed: seeds the minibatch order.
    """

    lr: float = 1e-3
    batch_size: int = 64
    steps: int = 0
    max_epochs: int = 10
    min_epochs: int = 2
    patience: int = 3
    val_fraction: float = 0.2
    val_scope: str = "all"
    protocol: str = "early-stopping"
    backend: str = "auto"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.val_scope not in ("all", "new"):
            raise ForgetfulError(f"val_scope {self.val_scope!r} must be 'all' or 'new'")
        if self.steps < 0:
            raise ForgetfulError(f"train steps {self.steps!r} must be a positive integer")

    @staticmethod
    def for_arch(arch: str, **overrides) -> "TrainConfig":
        """The ``early-stopping`` protocol's settings for ``arch``, with ``overrides``."""
        base = (dict(batch_size=4, max_epochs=20, min_epochs=5, patience=3) if arch in ("lstm", "gru")
                else dict(batch_size=64, max_epochs=10, min_epochs=2, patience=3))
        base.update(overrides)
        return TrainConfig(**base)

    @staticmethod
    def for_run(protocol: str, arch: str, steps: int | None = None, max_epochs: int | None = None,
                seed: int = 0) -> "TrainConfig":
        """The settings of ``protocol`` for estimator ``arch``.

        ``fixed-steps``: ``steps`` (default :data:`DEFAULT_STEPS`) gradient steps of
        :data:`PROTOCOL_BATCH`, no validation split. ``authors``: MLP 200 steps of batch 64, no
        split; recurrent batches of 2 trajectories, up to 50 epochs, early stopping with patience 3
        only after epoch 20, validation on 20% of each round's new trajectories. ``early-stopping``:
        :meth:`for_arch` (``max_epochs`` may override its cap). ``steps`` is only for fixed-steps and
        ``max_epochs`` only for early-stopping: giving either elsewhere is an error.
        """
        if protocol not in PROTOCOLS:
            raise ForgetfulError(f"train protocol {protocol!r} is unknown; valid: {', '.join(PROTOCOLS)}")
        family = "recurrent" if arch in ("lstm", "gru") else "mlp"
        if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps <= 0):
            raise ForgetfulError(f"train-steps={steps!r} must be a positive integer")
        if steps is not None and protocol != "fixed-steps":
            raise ForgetfulError(f"train-steps={steps} applies to --train-protocol fixed-steps only, "
                                 f"not {protocol!r}")
        if max_epochs and protocol != "early-stopping":
            raise ForgetfulError(f"max-epochs={max_epochs} applies to --train-protocol early-stopping only, "
                                 f"not {protocol!r}")
        if protocol == "fixed-steps":
            return TrainConfig(batch_size=PROTOCOL_BATCH[family], steps=steps or DEFAULT_STEPS[family],
                               val_fraction=0.0, protocol=protocol, seed=seed)
        if protocol == "authors":
            if family == "mlp":
                return TrainConfig(batch_size=64, steps=200, val_fraction=0.0, protocol=protocol, seed=seed)
            return TrainConfig(batch_size=2, max_epochs=50, min_epochs=20, patience=3, val_fraction=0.2,
                               val_scope="new", protocol=protocol, seed=seed)
        return TrainConfig.for_arch(arch, seed=seed, **({"max_epochs": max_epochs} if max_epochs else {}))

    def validation_side(self, traj_id: str, origin_round: int, round_: int, seed: int) -> bool:
        """Whether a stored trajectory is held out for validation in ``round_``."""
        if self.val_scope == "new" and origin_round != round_:
            return False
        return is_validation(traj_id, seed, self.val_fraction)


def is_validation(traj_id: str, seed: int, fraction: float) -> bool:
    if fraction <= 0:
        return False
    h = hashlib.blake2b(f"{seed}:{traj_id}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") / 2**64 < fraction

"""The four estimator architectures of the paper, with their parameter and MAC counts.

``mlp-wide`` (256, 128, 64) and ``mlp-narrow`` (128, 32, 32): ReLU MLPs over one history window.
``lstm`` and ``gru`` (hidden 32): one recurrent layer over the sequence of history windows of a
trajectory, its hidden state carried step by step and reset at every episode start. Each ends in
a linear layer to the context dimension.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..errors import ForgetfulError

MLP_WIDTHS = {"mlp-wide": (256, 128, 64), "mlp-narrow": (128, 32, 32)}
RNN_HIDDEN = {"lstm": 32, "gru": 32}
ARCHITECTURES = ("mlp-wide", "mlp-narrow", "lstm", "gru")


@dataclass(frozen=True)
class EstimatorSpec:
    """What is needed to rebuild an estimator: architecture and sizes.

    Attributes:
        arch: one of ``ARCHITECTURES``.
        input_dim: length of one history window (see ``features.HistoryLayout``).
        output_dim: number of context features.
    """

    arch: str
    input_dim: int
    output_dim: int

    def __post_init__(self) -> None:
        if self.arch not in ARCHITECTURES:
            raise ForgetfulError(f"unknown estimator {self.arch!r}; valid: {', '.join(ARCHITECTURES)}")
        if self.input_dim <= 0 or self.output_dim <= 0:
            raise ForgetfulError(f"estimator sizes must be positive, got input {self.input_dim}, "
                                 f"output {self.output_dim}")

    @property
    def recurrent(self) -> bool:
        return self.arch in RNN_HIDDEN


class MLPEstimator(nn.Module):
    def __init__(self, spec: EstimatorSpec):
        super().__init__()
        layers: list[nn.Module] = []
        d = spec.input_dim
        for w in MLP_WIDTHS[spec.arch]:
            layers += [nn.Linear(d, w), nn.ReLU()]
            d = w
        layers.append(nn.Linear(d, spec.output_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class RecurrentEstimator(nn.Module):
    """``forward`` takes (B, T, D) sequences; ``step`` advances (N, D) by one step with state."""

    def __init__(self, spec: EstimatorSpec):
        super().__init__()
        h = RNN_HIDDEN[spec.arch]
        cls = nn.LSTM if spec.arch == "lstm" else nn.GRU
        self.rnn = cls(spec.input_dim, h, batch_first=True)
        self.head = nn.Linear(h, spec.output_dim)
        self.is_lstm = spec.arch == "lstm"
        self.hidden = h

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y, _ = self.rnn(x)
        return self.head(y)

    def initial_state(self, n: int):
        z = torch.zeros(1, n, self.hidden)
        return (z, z.clone()) if self.is_lstm else z

    def step(self, x: torch.Tensor, state):
        y, state = self.rnn(x.unsqueeze(1), state)
        return self.head(y[:, 0]), state


def build(spec: EstimatorSpec) -> nn.Module:
    return RecurrentEstimator(spec) if spec.recurrent else MLPEstimator(spec)


def count_params(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def count_macs(spec: EstimatorSpec) -> int:
    """Multiply-accumulates of one forward step (one history window).

    Linear layers: in * out. Recurrent cells are counted the way the paper's table counts them
    (reproduced exactly for input 23, output 2): every gate's input and hidden matmuls plus its two
    bias additions, ``g * h * (in + h + 2)`` for ``g`` gates, plus the element-wise gate products,
    ``8 h`` for the LSTM and ``7 h`` for the GRU.
    """
    if spec.recurrent:
        h = RNN_HIDDEN[spec.arch]
        gates, elementwise = (4, 8) if spec.arch == "lstm" else (3, 7)
        return gates * h * (spec.input_dim + h + 2) + elementwise * h + h * spec.output_dim
    dims = (spec.input_dim, *MLP_WIDTHS[spec.arch], spec.output_dim)
    return int(sum(a * b for a, b in zip(dims[:-1], dims[1:])))


def describe(input_dim: int = 23, output_dim: int = 2) -> list[dict]:
    """Each architecture with its parameter count and MACs (``forgetful estimators``)."""
    out = []
    for arch in ARCHITECTURES:
        spec = EstimatorSpec(arch, input_dim, output_dim)
        out.append({"name": arch, "params": count_params(build(spec)), "macs": count_macs(spec)})
    return out

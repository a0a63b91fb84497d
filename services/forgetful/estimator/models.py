"""The four estimator architectures of the paper as PyTorch modules, with their parameter counts.

``mlp-wide`` (256, 128, 64) and ``mlp-narrow`` (128, 32, 32): ReLU MLPs over one history window.
``lstm`` and ``gru`` (hidden 32): one recurrent layer over the sequence of history windows of a
trajectory, its hidden state carried step by step and reset at every episode start. Each ends in
a linear layer to the context dimension.
"""

from __future__ import annotations

import torch
from torch import nn

# names, sizes and MAC counts are torch-free (the command line checks --estimator without torch);
# imported here too, as before
from .architectures import ARCHITECTURES, MLP_WIDTHS, RNN_HIDDEN, EstimatorSpec, count_macs  # noqa: F401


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


def describe(input_dim: int = 23, output_dim: int = 2) -> list[dict]:
    """Each architecture with its parameter count and MACs (``forgetful estimators``)."""
    out = []
    for arch in ARCHITECTURES:
        spec = EstimatorSpec(arch, input_dim, output_dim)
        out.append({"name": arch, "params": count_params(build(spec)), "macs": count_macs(spec)})
    return out

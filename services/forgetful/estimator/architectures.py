"""The four estimator architectures by name: their layer sizes, the spec that rebuilds one, MACs.

Torch-free, so that the command line checks ``--estimator`` (and prints its help) without
importing PyTorch; the modules themselves are built by :mod:`forgetful.estimator.models`.
"""

from __future__ import annotations

from dataclasses import dataclass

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

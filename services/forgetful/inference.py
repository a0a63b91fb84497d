"""Lean forward passes of plain MLPs for acting in the rollout and evaluation loops.

A rollout actor calls its networks once per batch step, hundreds of thousands of times a round.
For Pendulum's 128 copies the estimator's arithmetic is ~1M multiply-accumulates, done in a few
tens of microseconds, while the ``nn.Module`` machinery around it (hooks, ``__call__`` dispatch per
layer, the grad-mode decorator) costs as much again. :class:`MLPForward` runs an ``nn.Sequential``
of ``Linear`` layers and element-wise activations with the same kernels (``F.linear`` and the
activations, in place on each fresh layer output) on the module's own parameter tensors, under
``torch.inference_mode``: the outputs are bit-identical to ``module(x)`` (``tests/test_inference.py``),
and a weight update loaded into the module in place is seen at the next call.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

Step = Callable[[torch.Tensor], torch.Tensor]


def _activation(m: nn.Module) -> Step | None:
    """An in-place function equal to the activation module ``m``, or None if ``m`` is not one we know."""
    if isinstance(m, nn.ReLU):
        return torch.relu_
    if isinstance(m, nn.Tanh):
        return torch.tanh_
    if isinstance(m, nn.ELU):
        alpha = float(m.alpha)
        return lambda h: F.elu_(h, alpha)
    if isinstance(m, nn.LeakyReLU):
        slope = float(m.negative_slope)
        return lambda h: F.leaky_relu_(h, slope)
    return None


class MLPForward:
    """``seq(x)`` for 2-d float32 ``x`` without the module overhead; see the module docstring.

    Build it with :meth:`of`, which returns None for a module it cannot run exactly (anything but
    ``Linear``, ReLU/Tanh/ELU/LeakyReLU, and ``Flatten``/``Identity``, which are no-ops on 2-d input).
    """

    def __init__(self, layers: list[tuple[nn.Linear | None, Step | None]]):
        self._layers = layers

    @classmethod
    def of(cls, seq: nn.Module) -> "MLPForward | None":
        mods = list(seq) if isinstance(seq, nn.Sequential) else [seq]
        layers: list[tuple[nn.Linear | None, Step | None]] = []
        for m in mods:
            if isinstance(m, nn.Sequential):
                inner = cls.of(m)
                if inner is None:
                    return None
                layers += inner._layers
            elif isinstance(m, nn.Linear):
                layers.append((m, None))
            elif isinstance(m, (nn.Flatten, nn.Identity)):
                continue
            else:
                act = _activation(m)
                if act is None or not layers:  # first: it would run in place on the caller's input
                    return None
                layers.append((None, act))
        return cls(layers) if layers else None

    @property
    def linears(self) -> list[nn.Linear]:
        """The ``Linear`` layers in call order (their matrix products are the arithmetic of a call)."""
        return [lin for lin, _ in self._layers if lin is not None]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 2:
            raise ValueError(f"MLPForward takes (N, features) input, got shape {tuple(x.shape)}")
        with torch.inference_mode():
            h = x
            for lin, act in self._layers:
                h = F.linear(h, lin.weight, lin.bias) if lin is not None else act(h)
            return h

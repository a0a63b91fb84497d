"""Estimator weights as safetensors plus a protobuf ``WeightsManifest``; never pickle.

A reader rebuilds the model from the manifest only after checking that it describes the model it
expects (architecture, input layout, features, format, digest, tensor shapes); anything else is a
:class:`WeightsError` and nothing is loaded.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from ..errors import ForgetfulError
from ..proto import weights_pb2
from .features import HistoryLayout
from .models import EstimatorSpec, build

FORMAT_VERSION = 1


class WeightsError(ForgetfulError):
    """Weights that do not match the expected model, or that are not safetensors."""


@dataclass(frozen=True)
class EstimatorIdentity:
    """What a reader expects: the model and its input/output meaning.

    Attributes:
        run_id: run the weights belong to.
        spec: architecture and sizes.
        layout: history window layout (k, obs/act sizes, discrete actions).
        env: environment name.
        features: context features, in output order.
        norms: divisor of each feature (outputs are value / norm).
    """

    run_id: str
    spec: EstimatorSpec
    layout: HistoryLayout
    env: str
    features: tuple[str, ...]
    norms: tuple[float, ...]

    def architecture_json(self) -> str:
        return json.dumps({"arch": self.spec.arch, "layout": self.layout.as_dict()}, sort_keys=True)

    def normalisation_json(self) -> str:
        return json.dumps({"target": "value / norm", "norms": list(self.norms)}, sort_keys=True)


_DTYPES = {torch.float32: "F32", torch.float64: "F64", torch.float16: "F16", torch.int64: "I64"}


def serialise(model: torch.nn.Module, ident: EstimatorIdentity, version: int, round_: int,
              train_loss: float = float("nan"), val_loss: float | None = None) -> tuple[bytes, bytes]:
    """(manifest bytes, safetensors bytes) of ``model`` as weights ``version``."""
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    blob = st_save(tensors)
    m = weights_pb2.WeightsManifest(
        format_version=FORMAT_VERSION, run_id=ident.run_id, version=int(version), round=int(round_),
        estimator=ident.spec.arch, architecture_json=ident.architecture_json(),
        input_dim=ident.spec.input_dim, output_dim=ident.spec.output_dim, env=ident.env,
        features=list(ident.features), format="safetensors", sha256=hashlib.sha256(blob).hexdigest(),
        size_bytes=len(blob), train_loss=float(train_loss),
        val_loss=float("nan") if val_loss is None else float(val_loss),
        created_unix_ms=int(time.time() * 1000), normalisation_json=ident.normalisation_json())
    for name, t in tensors.items():
        m.tensors.add(name=name, dtype=_DTYPES.get(t.dtype, str(t.dtype)), shape=list(t.shape))
    return m.SerializeToString(), blob


def parse_manifest(data: bytes) -> weights_pb2.WeightsManifest:
    m = weights_pb2.WeightsManifest()
    try:
        m.ParseFromString(data)
    except Exception as e:  # protobuf raises DecodeError
        raise WeightsError(f"weights manifest does not decode: {e}") from None
    return m


def check_manifest(m: weights_pb2.WeightsManifest, ident: EstimatorIdentity) -> None:
    expect = {
        "format_version": FORMAT_VERSION, "run_id": ident.run_id, "estimator": ident.spec.arch,
        "input_dim": ident.spec.input_dim, "output_dim": ident.spec.output_dim, "env": ident.env,
        "format": "safetensors", "architecture_json": ident.architecture_json(),
        "normalisation_json": ident.normalisation_json(),
    }
    for k, v in expect.items():
        got = getattr(m, k)
        if got != v:
            raise WeightsError(f"weights manifest field {k}={got!r} does not match this model ({v!r})")
    if tuple(m.features) != tuple(ident.features):
        raise WeightsError(f"weights manifest features {list(m.features)} do not match {list(ident.features)}")


def load_weights(manifest: bytes, blob: bytes, ident: EstimatorIdentity,
                 model: torch.nn.Module | None = None) -> tuple[torch.nn.Module, weights_pb2.WeightsManifest]:
    """Check ``manifest`` against ``ident`` and ``blob`` against the manifest, then load.

    Returns the model (``model`` updated in place, or a new one) and the manifest.
    """
    m = parse_manifest(manifest)
    check_manifest(m, ident)
    if hashlib.sha256(blob).hexdigest() != m.sha256 or len(blob) != m.size_bytes:
        raise WeightsError(f"weights blob of version {m.version} does not match its manifest digest")
    try:
        tensors = st_load(blob)
    except (SafetensorError, Exception) as e:
        raise WeightsError(f"weights blob of version {m.version} is not safetensors: {e}") from None
    model = model if model is not None else build(ident.spec)
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if want != got:
        raise WeightsError(f"weights tensors {got} do not match the model's {want}")
    model.load_state_dict(tensors)
    return model, m


def norms_of(spec_env, features) -> tuple[float, ...]:
    return tuple(float(spec_env.feature(f).norm) for f in features)


__all__ = ["EstimatorIdentity", "WeightsError", "serialise", "parse_manifest", "check_manifest",
           "load_weights", "norms_of"]

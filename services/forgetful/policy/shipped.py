"""The policies shipped as package data (``forgetful/policies/<env>-<f1>+<f2>/``)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from ..envs import get_spec
from ..errors import ForgetfulError

ROOT = Path(__file__).resolve().parent.parent / "policies"

# (env, features) of every policy meant to ship; the folder must also exist with a manifest.
SHIPPED: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("pendulum", ("g",)),
    ("pendulum", ("g", "l")),
    ("acrobot", ("LINK_MASS_1", "LINK_LENGTH_1")),
    ("mountaincar", ("gravity", "force")),
    ("lunarlander", ("GRAVITY_X", "GRAVITY_Y")),
)


def folder_name(env: str, features: Sequence[str]) -> str:
    return f"{env}-{'+'.join(features)}"


def shipped_policies() -> list[tuple[str, tuple[str, ...], Path]]:
    """Every shipped policy present in the package: (env, features, folder)."""
    out = []
    if ROOT.is_dir():
        for d in sorted(ROOT.iterdir()):
            if (d / "manifest.json").is_file() and "-" in d.name:
                env, _, feats = d.name.rpartition("-")
                out.append((env, tuple(feats.split("+")), d))
    return out


def shipped_policy_dir(env: str, features: str | Sequence[str]) -> Path:
    """The folder of the shipped policy for ``env`` and ``features`` (order matters, as in the observation)."""
    spec = get_spec(env)
    feats = spec.resolve_features(features)
    d = ROOT / folder_name(spec.name, feats)
    if not (d / "manifest.json").is_file():
        have = ", ".join(f"{e} ({','.join(f)})" for e, f, _ in shipped_policies()) or "none"
        raise ForgetfulError(f"no shipped policy for environment {spec.name!r} with features "
                             f"{','.join(feats)!r}; shipped: {have}; train one with "
                             f"`forgetful train-policy --env {spec.name} --features {','.join(feats)} --out DIR`")
    return d

"""The contextual-environment registry: names, features, bounds and how each context reaches the physics.

Every feature carries a *normaliser* ``norm``: the value a context is divided by before it reaches
a policy or an estimator target. It is the feature's default, except where the default is 0
(LunarLander ``GRAVITY_X``), where a stated reference magnitude is used instead (a relative scale
would make the feature constant, the reference implementation's defect). See ``sampling.py`` for
how ``spread`` (the sampling width) is derived from the same numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Mapping

import gymnasium as gym
import numpy as np


from ..errors import ForgetfulError


class ContextError(ForgetfulError, ValueError):
    """A bad environment name, feature name or context value (the message names it)."""


@dataclass(frozen=True)
class Feature:
    """One context feature of an environment.

    Attributes:
        name: the feature's name (CARL's spelling).
        default: the value the unmodified environment uses.
        lower: the smallest allowed value (inclusive).
        upper: the largest allowed value (inclusive).
        reference: a positive magnitude used for normalising and sampling when ``default`` is 0;
            ignored otherwise.
    """

    name: str
    default: float
    lower: float
    upper: float
    reference: float | None = None

    @property
    def norm(self) -> float:
        """Divisor that maps a value to the dimensionless scale policies and estimators see."""
        if self.default != 0:
            return float(self.default)
        if not self.reference:
            raise ContextError(f"feature {self.name!r} has default 0 and no reference magnitude")
        return float(self.reference)

    @property
    def spread(self) -> float:
        """Magnitude of variation used by the samplers: |default|, or the reference when default is 0."""
        return abs(self.norm)

    def check(self, value: float, env: str) -> float:
        v = float(value)
        if not math.isfinite(v) or v < self.lower or v > self.upper:
            raise ContextError(
                f"context value {self.name}={value!r} is outside the bounds "
                f"[{self.lower}, {self.upper}] of environment {env!r}"
            )
        return v

    def as_dict(self) -> dict:
        return {"name": self.name, "default": self.default, "lower": _json_num(self.lower),
                "upper": _json_num(self.upper)}


def _json_num(x: float) -> float | str:
    # JSON has no infinity; the strings are what Python's float() reads back.
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x


Applier = Callable[[gym.Env, Mapping[str, float]], None]


@dataclass(frozen=True)
class EnvSpec:
    """How to build one contextual environment.

    Attributes:
        name: registry name (``forgetful envs`` lists them).
        backend: ``"gymnasium"`` or ``"brax"``.
        env_id: the gymnasium id, or the Brax environment name.
        features: every supported feature, in a fixed order.
        before_reset: writes the context into the unwrapped env before the inner ``reset()``.
        after_reset: writes it again after ``reset()`` where reset rebuilds the physics.
        make_kwargs: constructor arguments for ``gymnasium.make``.
    """

    name: str
    backend: str
    env_id: str
    features: tuple[Feature, ...]
    before_reset: Applier | None = None
    after_reset: Applier | None = None
    make_kwargs: Mapping[str, object] = field(default_factory=dict)

    def feature(self, name: str) -> Feature:
        for f in self.features:
            if f.name == name:
                return f
        raise ContextError(
            f"unknown feature {name!r} for environment {self.name!r}; "
            f"valid: {', '.join(f.name for f in self.features)}"
        )

    @property
    def feature_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.features)

    def full_context(self, context: Mapping[str, float] | None) -> dict[str, float]:
        """Every feature's value: the given ones checked against bounds, the others at default."""
        out = {f.name: f.default for f in self.features}
        for k, v in (context or {}).items():
            out[k] = self.feature(k).check(v, self.name)
        return out

    def resolve_features(self, names: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
        """Validate a feature list (``"g,l"`` or a sequence); order is kept, duplicates refused."""
        if isinstance(names, str):
            names = [n.strip() for n in names.split(",") if n.strip()]
        if not names:
            raise ContextError(f"no features given for environment {self.name!r}; "
                               f"valid: {', '.join(self.feature_names)}")
        for n in names:
            self.feature(n)
        if len(set(names)) != len(names):
            raise ContextError(f"duplicate feature in {','.join(names)!r}")
        return tuple(names)

    def as_dict(self) -> dict:
        return {"name": self.name, "backend": self.backend, "env_id": self.env_id,
                "features": [f.as_dict() for f in self.features]}


# --- appliers ---------------------------------------------------------------------------------

def _set_attrs(mapping: Mapping[str, str]) -> Applier:
    """Context written as attributes of the *instance* (never the class, which would leak)."""

    def apply(env: gym.Env, ctx: Mapping[str, float]) -> None:
        u = env.unwrapped
        for feat, attr in mapping.items():
            setattr(u, attr, float(ctx[feat]))

    return apply


def _lunar_before(env: gym.Env, ctx: Mapping[str, float]) -> None:
    # reset() builds the world from self.gravity; the constructor's assert does not run again.
    env.unwrapped.gravity = float(ctx["GRAVITY_Y"])


def _lunar_after(env: gym.Env, ctx: Mapping[str, float]) -> None:
    # reset() rebuilt the Box2D world: the full gravity vector must be written again.
    env.unwrapped.world.gravity = (float(ctx["GRAVITY_X"]), float(ctx["GRAVITY_Y"]))


def _mujoco_applier(friction: bool = True, gravity: bool = False, torso_mass: bool = False) -> Applier:
    """Write gravity / friction scale / torso mass into the instance's own ``MjModel``.

    The pristine values are remembered on first use, so a friction *scale* is always applied to
    the asset's friction, never compounded.
    """

    def apply(env: gym.Env, ctx: Mapping[str, float]) -> None:
        u = env.unwrapped
        model = u.model
        base = getattr(u, "_forgetful_base", None)
        if base is None:
            base = {"friction": model.geom_friction[:, 0].copy()}
            u._forgetful_base = base
        if friction:
            model.geom_friction[:, 0] = base["friction"] * float(ctx["friction"])
        if gravity:
            model.opt.gravity[2] = float(ctx["gravity"])
        if torso_mass:
            import mujoco

            bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
            model.body_mass[bid] = float(ctx["mass_torso"])

    return apply


INF = math.inf

_SPECS: list[EnvSpec] = [
    EnvSpec("pendulum", "gymnasium", "Pendulum-v1",
            (Feature("g", 10.0, 0.0, INF), Feature("l", 1.0, 1e-6, INF)),
            before_reset=_set_attrs({"g": "g", "l": "l"})),
    EnvSpec("lunarlander", "gymnasium", "LunarLander-v3",
            (Feature("GRAVITY_X", 0.0, -20.0, 20.0, reference=10.0),
             Feature("GRAVITY_Y", -10.0, -20.0, 0.01)),
            before_reset=_lunar_before, after_reset=_lunar_after,
            make_kwargs={"continuous": False}),
    EnvSpec("acrobot", "gymnasium", "Acrobot-v1",
            (Feature("LINK_MASS_1", 1.0, 0.1, 10.0), Feature("LINK_LENGTH_1", 1.0, 0.1, 10.0)),
            before_reset=_set_attrs({"LINK_MASS_1": "LINK_MASS_1", "LINK_LENGTH_1": "LINK_LENGTH_1"})),
    EnvSpec("mountaincar", "gymnasium", "MountainCar-v0",
            (Feature("gravity", 0.0025, 0.0, INF), Feature("force", 0.001, -INF, INF)),
            before_reset=_set_attrs({"gravity": "gravity", "force": "force"})),
    EnvSpec("ant", "gymnasium", "Ant-v5",
            (Feature("friction", 1.0, 0.0, 100.0), Feature("gravity", -9.8, -1000.0, -1e-6)),
            before_reset=_mujoco_applier(friction=True, gravity=True)),
    EnvSpec("halfcheetah", "gymnasium", "HalfCheetah-v5",
            (Feature("mass_torso", 6.25, 1e-6, INF), Feature("friction", 1.0, 0.0, 100.0)),
            before_reset=_mujoco_applier(friction=True, torso_mass=True)),
    EnvSpec("brax-ant", "brax", "ant",
            (Feature("friction", 1.0, 0.0, 100.0), Feature("gravity", -9.8, -1000.0, -1e-6))),
    EnvSpec("brax-halfcheetah", "brax", "halfcheetah",
            (Feature("mass_torso", 6.25, 1e-6, INF), Feature("friction", 1.0, 0.0, 100.0))),
]

REGISTRY: dict[str, EnvSpec] = {s.name: s for s in _SPECS}


def get_spec(name: str) -> EnvSpec:
    """The spec of a registered environment, or a :class:`ContextError` listing the valid names."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise ContextError(
            f"unknown environment {name!r}; valid: {', '.join(REGISTRY)}"
        ) from None


def list_envs() -> list[dict]:
    """Every environment with its features (name, default, lower, upper), as plain data."""
    return [{"name": s.name, "features": [f.as_dict() for f in s.features]} for s in _SPECS]


def normalise(spec: EnvSpec, features: tuple[str, ...], values: np.ndarray) -> np.ndarray:
    """Context values (..., F) in ``features`` order to the dimensionless scale (value / norm)."""
    norms = np.array([spec.feature(f).norm for f in features], dtype=np.float64)
    return (np.asarray(values, dtype=np.float64) / norms).astype(np.float32)


def denormalise(spec: EnvSpec, features: tuple[str, ...], scaled: np.ndarray) -> np.ndarray:
    norms = np.array([spec.feature(f).norm for f in features], dtype=np.float64)
    return np.asarray(scaled, dtype=np.float64) * norms

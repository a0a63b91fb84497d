"""``forgetful train-policy``: flag parsing only; the work is :func:`forgetful.policy.train_policy`."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Optional

import typer


def train_policy_cmd(
    env: str = typer.Option(..., "--env", help="Environment (see `forgetful envs`)."),
    features: str = typer.Option(..., "--features", help="Varied context features, comma separated, e.g. g,l."),
    out: Path = typer.Option(..., "--out", help="Artifact folder to write."),
    algo: Optional[str] = typer.Option(
        None, "--algo", help="ppo, ddpg, td3, sac, dqn (gymnasium envs) or brax-ppo (Brax envs); "
                             "default: the environment's reference algorithm."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Environment steps (default: rl-zoo x (2F+1))."),
    seed: int = typer.Option(0, "--seed", help="Seed of contexts, networks and envs."),
    train_contexts: int = typer.Option(300, "--train-contexts", help="Number of training contexts."),
    eval_episodes: int = typer.Option(10, "--eval-episodes", help="Episodes per evaluation context for J*."),
    eval_sets: int = typer.Option(5, "--eval-sets", help="Evaluation sets (seeds 100, 101, ...)."),
    eval_set_size: int = typer.Option(100, "--eval-set-size", help="Contexts per evaluation set."),
    eval_max_steps: Optional[int] = typer.Option(None, "--eval-max-steps",
                                                 help="Cut evaluation episodes after N steps (default: env limit)."),
    checkpoint_every: Optional[int] = typer.Option(None, "--checkpoint-every",
                                                   help="Steps between validation checks (default steps/20)."),
    checkpoint_contexts: int = typer.Option(8, "--checkpoint-contexts",
                                            help="Validation contexts per check (best checkpoint kept)."),
    hp: Optional[str] = typer.Option(None, "--hp", help='Hyperparameter overrides as JSON, e.g. \'{"n_envs": 4}\'.'),
    baselines: bool = typer.Option(True, "--baselines/--no-baselines",
                                   help="Also record default-context and random returns."),
    threads: int = typer.Option(1, "--threads", help="Torch threads."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing artifact in --out."),
) -> None:
    """Train a universal policy K(s, c) and write its artifact folder (weights, manifest, contexts, J*)."""
    from ..errors import ForgetfulError
    from .train import PolicyConfig, train_policy

    overrides = {}
    if hp:
        try:
            overrides = json.loads(hp)
        except json.JSONDecodeError as e:
            raise ForgetfulError(f"--hp is not valid JSON ({e}): {hp!r}") from None
        if not isinstance(overrides, dict):
            raise ForgetfulError(f"--hp must be a JSON object, got {hp!r}")
    cfg = PolicyConfig(env=env, features=features, out=out, algo=algo, steps=steps, seed=seed,
                       n_train_contexts=train_contexts, eval_episodes=eval_episodes,
                       n_eval_sets=eval_sets, eval_set_size=eval_set_size, eval_max_steps=eval_max_steps,
                       checkpoint_every=checkpoint_every,
                       checkpoint_contexts=checkpoint_contexts, baselines=baselines, threads=threads,
                       progress=progress, overwrite=overwrite, overrides=overrides,
                       command=shlex.join(["forgetful"] + sys.argv[1:]))
    d = train_policy(cfg)
    summary = json.loads((d / "j_star.json").read_text()).get("summary", {})
    typer.echo(json.dumps({"out": str(d), **summary}))

"""``forgetful train-policy`` and ``forgetful policy check|mirror``: flag parsing only; the work is
:func:`forgetful.policy.train_policy`, :mod:`forgetful.policy.value` and :mod:`forgetful.policy.mirror`."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Optional

import typer


# CLI parameter -> PolicyConfig field, for the flags a resumed run compares with its checkpoint.
_FIELD = {"env": "env", "features": "features", "out": "out", "algo": "algo", "steps": "steps", "seed": "seed",
          "train_contexts": "n_train_contexts", "context_sampling": "context_sampling",
          "eval_episodes": "eval_episodes", "eval_sets": "n_eval_sets",
          "eval_set_size": "eval_set_size", "eval_max_steps": "eval_max_steps", "val_every": "val_every",
          "val_contexts": "val_contexts", "hp": "overrides", "baselines": "baselines", "threads": "threads",
          "progress": "progress", "overwrite": "overwrite", "checkpoint_every": "checkpoint_every",
          "init_from": "init_from", "mirror": "mirror"}


def train_policy_cmd(
    ctx: typer.Context,
    env: Optional[str] = typer.Option(None, "--env", help="Environment (see `forgetful envs`); required unless --resume."),
    features: Optional[str] = typer.Option(None, "--features",
                                           help="Varied context features, comma separated, e.g. g,l; required unless --resume."),
    out: Optional[Path] = typer.Option(None, "--out", help="Artifact folder to write; required unless --resume."),
    algo: Optional[str] = typer.Option(
        None, "--algo", help="ppo, ddpg, td3, sac, dqn (gymnasium envs) or brax-ppo (Brax envs); "
                             "default: the environment's reference algorithm."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Environment steps (default: rl-zoo x (2F+1))."),
    seed: int = typer.Option(0, "--seed", help="Seed of contexts, networks and envs."),
    train_contexts: int = typer.Option(300, "--train-contexts", help="Number of training contexts."),
    context_sampling: str = typer.Option(
        "authors", "--context-sampling", help="How training and validation contexts are drawn: authors (the "
                                             "reference's normal around the default), uniform (over the "
                                             "evaluation range) or edges (over that range, more often "
                                             "near its ends: the arcsine density)."),
    eval_episodes: int = typer.Option(10, "--eval-episodes", help="Episodes per evaluation context for J*."),
    eval_sets: int = typer.Option(5, "--eval-sets", help="Evaluation sets (seeds 100, 101, ...)."),
    eval_set_size: int = typer.Option(100, "--eval-set-size", help="Contexts per evaluation set."),
    eval_max_steps: Optional[int] = typer.Option(None, "--eval-max-steps",
                                                 help="Cut evaluation episodes after N steps (default: env limit)."),
    val_every: Optional[int] = typer.Option(None, "--val-every",
                                            help="Steps between validation checks, best weights kept (default "
                                                 "steps/20). Was --checkpoint-every before resumable checkpoints."),
    val_contexts: int = typer.Option(8, "--val-contexts", "--checkpoint-contexts",
                                     help="Validation contexts per check (--checkpoint-contexts: the old name)."),
    checkpoint_every: Optional[int] = typer.Option(
        None, "--checkpoint-every", help="Steps between resumable checkpoints, written to OUT/checkpoint "
                                         "(SB3 algorithms; the last one is kept)."),
    resume: Optional[Path] = typer.Option(
        None, "--resume", help="Continue the run that wrote this checkpoint folder to --steps (default: its "
                               "own); other flags, when given, must equal the checkpoint's."),
    init_from: Optional[Path] = typer.Option(
        None, "--init-from", help="Start from this PPO artifact's weights (a warm start: new optimiser, schedule "
                                  "and step count; its weights compete in validation at step 0)."),
    mirror: Optional[str] = typer.Option(
        None, "--mirror", help="negative or positive: train on that side of the reflected feature only "
                               "(LunarLander's GRAVITY_X; every context folded onto it) and write a mirrored "
                               "artifact, acting on the other side through the reflection."),
    hp: Optional[str] = typer.Option(None, "--hp", help='Hyperparameter overrides as JSON, e.g. \'{"n_envs": 4}\'.'),
    baselines: bool = typer.Option(True, "--baselines/--no-baselines",
                                   help="Also record default-context and random returns."),
    threads: int = typer.Option(1, "--threads", help="Torch threads."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing artifact in --out."),
) -> None:
    """Train a universal policy K(s, c) and write its artifact folder (weights, manifest, contexts, J*)."""
    from ..errors import ForgetfulError
    from .train import PolicyConfig, config_from_checkpoint, train_policy

    overrides = {}
    if hp:
        try:
            overrides = json.loads(hp)
        except json.JSONDecodeError as e:
            raise ForgetfulError(f"--hp is not valid JSON ({e}): {hp!r}") from None
        if not isinstance(overrides, dict):
            raise ForgetfulError(f"--hp must be a JSON object, got {hp!r}")
    values = dict(env=env, features=features, out=out, algo=algo, steps=steps, seed=seed,
                  train_contexts=train_contexts, context_sampling=context_sampling,
                  eval_episodes=eval_episodes, eval_sets=eval_sets, eval_set_size=eval_set_size, eval_max_steps=eval_max_steps, val_every=val_every,
                  val_contexts=val_contexts, hp=overrides, baselines=baselines, threads=threads,
                  progress=progress, overwrite=overwrite, checkpoint_every=checkpoint_every,
                  init_from=init_from, mirror=mirror)
    command = shlex.join(["forgetful"] + sys.argv[1:])
    if resume is not None:
        given = {_FIELD[k]: v for k, v in values.items()
                 if getattr(ctx.get_parameter_source(k), "name", None) == "COMMANDLINE"}
        if "features" in given:
            given["features"] = tuple(f.strip() for f in given["features"].split(","))
        cfg = config_from_checkpoint(resume, **given, command=command)
    else:
        for flag, v in (("--env", env), ("--features", features), ("--out", out)):
            if v is None:
                raise ForgetfulError(f"{flag} is required (unless --resume continues a checkpoint)")
        cfg = PolicyConfig(**{_FIELD[k]: v for k, v in values.items()}, command=command)
    d = train_policy(cfg)
    summary = json.loads((d / "j_star.json").read_text()).get("summary", {})
    typer.echo(json.dumps({"out": str(d), **summary}))


def policy_check_cmd(
    folder: Path = typer.Argument(..., help="A policy artifact folder."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of lines."),
    min_share_beats_default: Optional[float] = typer.Option(
        None, "--min-share-beats-default", help="Least share of contexts where J* beats the default context."),
    min_j_star_mean: Optional[float] = typer.Option(None, "--min-j-star-mean", help="Least mean J*."),
    min_abs_j_star: Optional[float] = typer.Option(None, "--min-abs-j-star", help="Least |J*| of any context."),
    min_gain: Optional[float] = typer.Option(None, "--min-gain", help="Least mean_gain_over_default."),
) -> None:
    """Print an artifact's value of information (recomputed from j_star.json when not stored)
    and the 95% interval of its share of contexts where J* beats the default; exit 1 with one line
    when it misses a threshold given by a flag (thresholds apply to the measured values)."""
    from .value import artifact_share_interval, artifact_value, failures

    voi, recomputed = artifact_value(folder)
    ci = list(artifact_share_interval(folder))
    if as_json:
        typer.echo(json.dumps({"folder": str(folder), "recomputed": recomputed, "value_of_information": voi,
                               "share_j_star_beats_default_ci95": ci}))
    else:
        for k, v in voi.items():
            typer.echo(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}")
            if k == "share_j_star_beats_default":
                typer.echo(f"  95% interval (Wilson, over contexts): [{ci[0]:.4g}, {ci[1]:.4g}]")
        if recomputed:
            typer.echo("(recomputed from j_star.json: the stored summary has no value_of_information)")
    bad = failures(voi, min_share_beats_default, min_j_star_mean, min_abs_j_star, min_gain)
    if bad:
        typer.echo(f"{folder} fails the acceptance: {'; '.join(bad)}", err=True)
        raise typer.Exit(1)


def policy_mirror_cmd(
    source: Path = typer.Argument(..., help="The policy artifact folder to mirror (LunarLander, GRAVITY_X varied)."),
    out: Path = typer.Option(..., "--out", help="Artifact folder to write."),
    keep: Optional[str] = typer.Option(None, "--keep", help="negative or positive: the side of the feature "
                                                            "acted on as it is (default: the one with the "
                                                            "higher mean return on the choice contexts)."),
    choice_contexts: int = typer.Option(200, "--choice-contexts",
                                        help="Held-out contexts (uniform over the evaluation range) the side is "
                                             "chosen on."),
    choice_episodes: int = typer.Option(5, "--choice-episodes", help="Episodes per choice context."),
    seed: int = typer.Option(0, "--seed", help="Seed of the choice contexts and episodes (offset by 20,000)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing artifact in --out."),
) -> None:
    """Write a mirrored copy of an artifact: one side of the feature's range acted on as it is, the
    other through the task's reflection; the side with the higher mean return on held-out contexts
    is kept. Then J* and the baselines are computed as the source's were."""
    from .mirror import mirror_artifact

    block = mirror_artifact(source, out, keep, choice_contexts, choice_episodes, seed, overwrite)
    summary = json.loads((out / "j_star.json").read_text()).get("summary", {})
    typer.echo(json.dumps({"out": str(out), "kept": block["kept"], "choice_mean_return": block["choice"]["mean_return"],
                           **summary}))


policy_app = typer.Typer(add_completion=False, no_args_is_help=True, help="Inspect universal-policy artifacts.")
policy_app.command("check")(policy_check_cmd)
policy_app.command("mirror")(policy_mirror_cmd)

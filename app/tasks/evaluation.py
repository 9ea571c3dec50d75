"""The `evaluate` job kind: Max, Min, Average and Std of the game's score for a policy, a bot or
a demo selection, as the paper's tables give them.

- `policy`: fresh episodes of the policy on the game's batched env
  (`agents.evaluate.evaluate_policy`); the result is also kept on the policy's row as its
  evaluation (`policies show`).
- `bot`: fresh episodes of the scripted bot through the game's key map
  (`agents.demonstrations.record_bot`), scored as recorded.
- `demos`: the recorded episodes of the selection that ran to their end, scored as recorded.

The score is the game's `score`: Apple's apples, Gopher's points, and for the racer the paper's
metric, the mean metres raced per 5 s window (0 for a window with a crash or off the track).
Defaults per game (docs/results.md): 400 episodes on Apple, 30 on Gopher, 20 on the racer,
on seeds apart from those the trainers choose checkpoints on.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field, model_validator
from sqlalchemy.orm import Session

from app.demos import DemoSelection
from app.jobs.kinds import FieldError, JobContext, JobKind, JobParams, Seed
from app.policies import get_policy_row, record_evaluation
from app.tasks.common import GameName, check_bot, check_policy, job_demonstrations, load_policy_of
from games import GAMES

EPISODES = {"apple": 400, "gopher": 30, "racer": 20}
SEEDS = {"apple": 20_000, "gopher": 20_000, "racer": 10_000}
NUM_ENVS = {"apple": 100, "gopher": 10, "racer": 10}
METRICS = {
    "apple": "apples eaten per episode",
    "gopher": "game points per episode",
    "racer": "mean metres raced per 5 s window (0 for a window with a crash or off the track)",
}


class EvaluateParams(JobParams):
    game: GameName = "apple"
    policy: int | None = None
    bot: str | None = None
    demos: DemoSelection | None = None
    """Score recorded episodes instead of playing fresh ones."""
    episodes: int | None = Field(default=None, gt=0)
    """Default: 400 on Apple, 30 on Gopher, 20 on the racer (ignored for demos)."""
    seed: Seed | None = None
    """Episode seeds start here (default: 20,000 on Apple and Gopher, 10,000 on the racer)."""

    @model_validator(mode="after")
    def _one_subject(self) -> EvaluateParams:
        given = [name for name in ("policy", "bot", "demos") if getattr(self, name) is not None]
        if len(given) != 1:
            raise FieldError("policy", "give exactly one of policy, bot and demos")
        return self


def check_evaluate(session: Session, params: EvaluateParams) -> None:
    check_bot(params.game, params.bot)
    check_policy(session, params.policy, params.game, "policy")


def env_kwargs(game: str) -> dict[str, Any]:
    """The env settings every score of `game` is taken with (Gopher's episodes end at a play
    session's length), the discrete recipes' `eval_env_kwargs`."""
    from agents.pipelines.discrete import RECIPES

    return dict(RECIPES[game].eval_env_kwargs) if game in RECIPES else {}


def run_evaluate(context: JobContext, params: EvaluateParams) -> dict[str, Any]:
    from agents.demonstrations import record_bot
    from agents.evaluate import evaluate_policy, summarize_demonstrations

    game = params.game
    episodes = params.episodes or EPISODES[game]
    seed = SEEDS[game] if params.seed is None else params.seed
    subject: dict[str, Any]
    context.progress.update(phase="evaluation", done=0, total=episodes, unit="episodes")
    if params.policy is not None:
        policy = load_policy_of(context, params.policy)
        summary = evaluate_policy(
            policy,
            game,
            episodes,
            num_envs=min(NUM_ENVS[game], episodes),
            seed=seed,
            env_kwargs=env_kwargs(game) or None,
        )
        subject = {"policy": params.policy}
    elif params.bot is not None:
        recorded = record_bot(
            GAMES[game], params.bot, num_episodes=episodes, seed=seed, env_kwargs=env_kwargs(game)
        )
        summary = summarize_demonstrations(recorded)
        subject = {"bot": params.bot}
    else:
        demos = job_demonstrations(context, game)
        summary = summarize_demonstrations(demos)
        subject = {"demos": demos.episode_ids}
    result = {
        "game": game,
        **subject,
        **summary.as_row(),
        "seed": seed,
        "metric": METRICS.get(game, "score"),
    }
    context.progress.update(
        phase="evaluation", done=summary.episodes, total=summary.episodes, unit="episodes"
    )
    if params.policy is not None:
        with context.session_factory() as session:
            record_evaluation(session, get_policy_row(session, params.policy), result)
            session.commit()
    return result


EVALUATE = JobKind(
    "evaluate",
    EvaluateParams,
    run_evaluate,
    uses_torch=True,
    check=check_evaluate,
    description="Max/Min/Average/Std of the game's score for a policy, a bot or a demo selection",
)

"""The timing a training job stores with its student: how the new policy plays in time beside
its demonstrators.

A student's score says where it goes, not when: whether it holds a key, waits and reacts as the
people it learnt from do (`agents.behaviour.TIMING_STATISTICS`). So when `train_student` or
`train_gail` has trained a student on human demos, the job rolls the policy out for
`timing_episodes` episodes (episode k seeded `evaluate`'s seed + k, on the env and settings the
`evaluate` kind scores it on) and keeps, in the policy's metrics and the job's result under
`TIMING_KEY`, `{"episodes", "seed", "statistics": agents.behaviour.timing_histograms(...)}`:
the rollouts' and the training demos' histograms on shared bins, with medians. The web pages
only read and draw them (`app.web.timing`): the web process never imports torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any

from pydantic import Field

from app.jobs.kinds import JobContext
from app.tasks.evaluation import SEEDS, env_kwargs
from games import GAMES

if TYPE_CHECKING:
    from agents.demonstrations import Demonstrations
    from agents.training import TrainResult

TIMING_KEY = "timing_histograms"
TIMING_EPISODES = 5
TimingEpisodes = Annotated[int, Field(ge=0, le=100)]
"""Episodes of the new policy rolled out for its timing histograms; 0 stores none."""


def timing_of(
    context: JobContext, result: TrainResult, demos: Demonstrations | None, episodes: int
) -> dict[str, Any]:
    """`{TIMING_KEY: ...}` for the trained student beside `demos`, its demonstrators; empty
    when the run was stopped (it registers nothing), it learnt from no demos, or `episodes` is
    0."""
    if result.stopped or demos is None or episodes == 0:
        return {}
    from agents.behaviour import timing_histograms
    from agents.demonstrations import record_policy

    game = demos.game
    seed = SEEDS[game]
    context.log(f"rolling the policy out for {episodes} episodes to compare its timing")
    rollouts = record_policy(
        result.policy, GAMES[game].env_id, episodes, seed=seed, env_kwargs=env_kwargs(game)
    )
    statistics = timing_histograms(rollouts, demos)
    for name, entry in statistics.items():
        medians = [entry[side]["median"] for side in ("policy", "demonstrators")]
        context.log(f"{name}: median {medians[0]:.3g} (demonstrators {medians[1]:.3g})")
    return {TIMING_KEY: {"episodes": episodes, "seed": seed, "statistics": statistics}}

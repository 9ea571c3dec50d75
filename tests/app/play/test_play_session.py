"""What a play session records of each step and of its end, checked against the game itself:
the session's own time limit, each step's kept infos and the score made from them, the final
observation, and the episode each pause and resume is recorded under. Sessions run on
`FastClock` with an in-memory sink, as in tests/app/play/test_play_streaming.py.
"""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Any

import numpy as np

from app.models import EpisodeStatus
from app.play.actors import Actor, BotActor, Decision, HumanActor, ReplayActor
from app.play.session import FastClock, PlaySession
from games import GAMES, GameSpec
from tests.app.play.test_play_streaming import MemorySink, run

APPLE = GAMES["apple"]
RACER = GAMES["racer"]


class EventSink(MemorySink):
    """Keeps the episode each event was recorded under, too."""

    def __init__(self) -> None:
        super().__init__()
        self.event_episodes: list[str] = []

    def add_event(self, episode_id: str, kind: str, step: int, detail: dict[str, Any]) -> None:
        self.event_episodes.append(episode_id)
        super().add_event(episode_id, kind, step, detail)


def played(spec: GameSpec, actor: Actor, seed: int) -> tuple[MemorySink, PlaySession]:
    """`actor` plays one episode of `spec` on `seed` to its end."""

    async def scenario() -> tuple[MemorySink, PlaySession]:
        sink = MemorySink()
        session = PlaySession(spec, actor, sink, seed=seed, clock=FastClock())
        session.start()
        await asyncio.wait_for(session.done.wait(), 60)
        return sink, session

    result: tuple[MemorySink, PlaySession] = run(scenario())
    return result


def test_a_session_ends_at_its_own_length_even_where_the_game_would_go_on() -> None:
    """A game of 1 s on an env whose own limit is 30 s: exactly 30 steps, the last truncated,
    none terminated."""
    short = dataclasses.replace(APPLE, duration_s=1.0)
    sink, _ = played(short, BotActor(short, "humanlike", seed=4), seed=4)
    assert [step.index for step in sink.steps] == list(range(round(short.fps)))
    assert [step.truncated for step in sink.steps] == [False] * 29 + [True]
    assert not any(step.terminated for step in sink.steps)
    (end,) = sink.ends
    assert (end.status, end.steps) == ("completed", 30)


def test_a_session_longer_than_its_game_ends_where_the_game_truncates() -> None:
    """The env's own 30 s limit still ends a session allowed 60 s."""
    long = dataclasses.replace(APPLE, duration_s=60.0)
    sink, _ = played(long, BotActor(long, "humanlike", seed=4), seed=4)
    env_limit = round(APPLE.fps * APPLE.duration_s)
    assert len(sink.steps) == env_limit and sink.steps[-1].truncated
    assert not any(step.truncated for step in sink.steps[:-1])


def test_each_step_keeps_the_games_infos_and_the_score_is_made_from_them() -> None:
    """The racer scores from its steps' `incident` infos: every step records it, as the game
    reported it, and the end's score is the game's score of the recorded steps."""
    short = dataclasses.replace(RACER, duration_s=10.0)  # two of the score's 5 s windows
    sink, session = played(short, BotActor(short, "humanlike", seed=2), seed=2)
    env = short.make_play_env()
    env.reset(seed=session.seed)
    expected: list[dict[str, Any]] = []
    for step in sink.steps:
        _, _, _, _, info = env.step(step.action)
        expected.append({key: info[key] for key in short.info_keys if key in info})
    env.close()
    kept = [{key: step.info[key] for key in short.info_keys} for step in sink.steps]
    assert kept == expected
    (end,) = sink.ends
    rewards = [step.reward for step in sink.steps]
    assert end.score == short.score(rewards, expected) > 0


def test_the_end_records_the_observation_after_the_last_step() -> None:
    short = dataclasses.replace(APPLE, duration_s=2.0)
    sink, session = played(short, BotActor(short, "humanlike", seed=6), seed=6)
    env = APPLE.make_play_env()
    observation, _ = env.reset(seed=session.seed)
    for step in sink.steps:
        np.testing.assert_array_equal(step.observation, observation)
        observation, *_ = env.step(step.action)
    env.close()
    (end,) = sink.ends
    np.testing.assert_array_equal(end.final_observation, observation)


def test_pauses_and_resumes_are_recorded_under_the_sessions_episode() -> None:
    async def scenario() -> tuple[EventSink, PlaySession]:
        sink = EventSink()
        session = PlaySession(APPLE, HumanActor(APPLE), sink, seed=3, clock=FastClock())
        session.start()
        await asyncio.sleep(0)
        session.pause("hidden")
        session.unpause("hidden")
        await session.end(EpisodeStatus.ABANDONED, "stop")
        return sink, session

    sink, session = run(scenario())
    assert [kind for kind, _, _ in sink.events] == ["pause", "resume"]
    assert sink.event_episodes == [session.episode_id] * 2


def test_a_replay_shorter_than_its_game_ends_completed_when_its_actions_run_out() -> None:
    sink, session = played(APPLE, ReplayActor([0, 1, 2, 3, 4, 0, 1], name="short"), seed=8)
    assert [step.action for step in sink.steps] == [0, 1, 2, 3, 4, 0, 1]
    (end,) = sink.ends
    assert (end.status, end.steps, end.flags) == ("completed", 7, {"ended_by": "actor_exhausted"})
    assert session.done.is_set()


class FailingActor(HumanActor):
    """Plays a few steps, then its decision raises, as a broken policy would."""

    def __init__(self, steps: int) -> None:
        super().__init__(APPLE)
        self.left = steps

    def decide(self, observation: Any, info: Any) -> Decision:
        if self.left == 0:
            raise ValueError("the policy broke")
        self.left -= 1
        return super().decide(observation, info)


def test_a_game_loop_that_fails_ends_its_episode_interrupted_by_error_with_its_steps() -> None:
    sink, session = played(APPLE, FailingActor(steps=5), seed=8)
    assert [step.index for step in sink.steps] == list(range(5))
    (end,) = sink.ends
    assert (end.status, end.steps, end.flags) == ("interrupted", 5, {"ended_by": "error"})
    assert session.done.is_set()

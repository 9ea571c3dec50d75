"""A policy's own control rate carried through the product (`agents.control_rate`): a Gopher
student of the play env's 60 Hz recordings is trained, evaluated, recorded, watched and judged
at frame skip 1 (60 decisions a second); a policy file from before the field keeps Gopher's
agent steps (frame skip 4) everywhere."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from sqlalchemy import Engine

import agents.evaluate
import agents.judge
from agents import control_rate, distill
from agents.behaviour import steps_per_second
from agents.demonstrations import Demonstrations, record_bot, record_policy
from agents.policy import Policy, load_policy, read_policy_metadata, save_policy
from app.db import make_session_factory
from app.models import Episode
from app.play.actors import PolicyActor
from app.policies import load_stored_policy
from app.settings import get_settings
from app.web.routes.recordings import load_policy_actor
from games import GAMES, gopher
from tests.jobs_support import jobs_run

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class Spy:
    """The vector envs `agents.evaluate` makes, and how often a `Policy` was asked to act."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.envs: list[gym.vector.VectorEnv] = []
        self.acts = 0
        made = agents.evaluate.make_vector_env
        act = Policy.act

        def make(env_id: str, num_envs: int, env_kwargs: Any = None) -> gym.vector.VectorEnv:
            envs = made(env_id, num_envs, env_kwargs)
            self.envs.append(envs)
            return envs

        def counted(policy: Policy, observation: np.ndarray) -> Any:
            self.acts += 1
            return act(policy, observation)

        monkeypatch.setattr(agents.evaluate, "make_vector_env", make)
        monkeypatch.setattr(Policy, "act", counted)

    def frame_skips(self) -> list[int]:
        return [int(env.unwrapped._frameskip) for env in self.envs[-1].envs]  # type: ignore[attr-defined]


@pytest.fixture(scope="module")
def play_rate_student(tmp_path_factory: pytest.TempPathFactory, one_torch_thread: None) -> Path:
    """A Gopher BC student of the heuristic bot's 60 Hz play-env frames, saved."""
    frames = record_bot(
        GAMES["gopher"], "heuristic", num_steps=600, seed=3, make_env=gopher.make_play_env
    )
    trained = distill.train(distill.DistillConfig(epochs=1, timing="markov"), frames)
    return save_policy(trained.policy, tmp_path_factory.mktemp("rate") / "student.pt")


@pytest.fixture
def old_file(play_rate_student: Path, tmp_path: Path) -> Path:
    """The same student written as files were before they said their rate."""
    archive = torch.load(play_rate_student, weights_only=True)
    metadata = json.loads(archive["metadata"])
    del metadata["frame_skip"]
    path = tmp_path / "old.pt"
    torch.save({"metadata": json.dumps(metadata), "state_dict": archive["state_dict"]}, path)
    return path


def test_the_env_at_a_rate_keeps_the_session_as_long_in_frames() -> None:
    env_id = GAMES["gopher"].env_id
    assert control_rate.rate_env(env_id, 1, {"max_episode_steps": 1800}) == (
        env_id,
        {"max_episode_steps": 7200, "frame_skip": 1},
    )
    assert control_rate.rate_env(env_id, 4, {"max_episode_steps": 7200, "frame_skip": 1}) == (
        env_id,
        {"max_episode_steps": 1800, "frame_skip": 4},
    )
    with pytest.raises(ValueError, match=r"one of \[1, 4\] for 'gopher', got 3"):
        control_rate.rate_env(env_id, 3)
    with pytest.raises(ValueError, match="cannot act at frame skip 4"):
        control_rate.rate_env(GAMES["apple"].env_id, 4)
    assert control_rate.default_frame_skip("gopher") == 4
    assert control_rate.default_frame_skip("apple") == control_rate.default_frame_skip("racer") == 1


def test_demos_at_two_rates_are_refused_naming_the_rates() -> None:
    frames = record_bot(
        GAMES["gopher"], "heuristic", num_steps=40, seed=1, make_env=gopher.make_play_env
    )
    mixed = Demonstrations((*frames, *agents.judge.at_agent_rate(frames)))
    with pytest.raises(ValueError, match=r"frame skips \[1, 4\]"):
        distill.train(distill.DistillConfig(epochs=1, timing="markov"), mixed)


def test_a_student_of_60_hz_demos_is_evaluated_and_rolled_out_at_frame_skip_1(
    play_rate_student: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    policy = load_policy(play_rate_student, game="gopher")
    assert read_policy_metadata(play_rate_student)["frame_skip"] == policy.frame_skip == 1
    spy = Spy(monkeypatch)
    agents.evaluate.evaluate_policy(
        policy, "gopher", 1, num_envs=1, env_kwargs={"max_episode_steps": 10}
    )
    assert spy.frame_skips() == [1]
    # The session cap given in agent steps is kept as long in frames.
    assert spy.envs[-1].envs[0].spec.max_episode_steps == 40  # type: ignore[attr-defined]
    rollout = record_policy(policy, GAMES["gopher"].env_id, 1, env_kwargs={"max_episode_steps": 10})
    assert len(rollout[0]) == 40 and steps_per_second(rollout[0]) == gopher.FPS


def test_an_old_policy_file_without_its_rate_keeps_gophers_agent_steps(
    old_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    policy = load_policy(old_file, game="gopher")
    assert "frame_skip" not in policy.metadata and policy.frame_skip == 4
    spy = Spy(monkeypatch)
    agents.evaluate.evaluate_policy(
        policy, "gopher", 1, num_envs=1, env_kwargs={"max_episode_steps": 10}
    )
    assert spy.frame_skips() == [4]
    rollout = record_policy(policy, GAMES["gopher"].env_id, 1, env_kwargs={"max_episode_steps": 10})
    assert len(rollout[0]) == 10 and steps_per_second(rollout[0]) == gopher.FPS / 4
    # On the play env (record_demos, the watch page) it decides once per 4 frames, and holds.
    actor = PolicyActor(policy, "old")
    env = gopher.make_play_env(render_mode=None)
    observation, info = env.reset(seed=0)
    actor.reset(observation, info)
    before = spy.acts
    actions = []
    for _ in range(12):
        actions.append(actor.decide(observation, info).action)
        observation, *_, info = env.step(actions[-1])
    env.close()
    assert actor.ticks_per_decision == 4 and spy.acts - before == 3
    assert actions[0:4] == [actions[0]] * 4 and actions[8:12] == [actions[8]] * 4
    assert control_rate.judged_frame_skip("gopher", [policy]) == 4
    assert control_rate.judged_frame_skip("gopher", []) == 4


def test_a_policy_file_with_a_rate_its_game_has_not_is_refused(
    play_rate_student: Path, tmp_path: Path
) -> None:
    archive = torch.load(play_rate_student, weights_only=True)
    metadata = json.loads(archive["metadata"])
    path = tmp_path / "bad.pt"
    for bad in (3, "1", True):
        metadata["frame_skip"] = bad
        torch.save({"metadata": json.dumps(metadata), "state_dict": archive["state_dict"]}, path)
        with pytest.raises(ValueError, match="metadata field frame_skip"):
            load_policy(path)


@pytest.fixture
def gopher_recordings(configured: Engine, capsys: pytest.CaptureFixture[str]) -> list[str]:
    """Two heuristic-bot episodes recorded on the play env (60 Hz), standing in for people."""
    status, recorded = jobs_run(
        capsys, "record_demos", game="gopher", bot="heuristic", episodes=2, seed=0
    )
    assert status == 0, recorded
    return list(recorded["episode_ids"])


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_train_student_learns_gopher_at_the_play_rate_and_every_job_plays_it_there(
    configured: Engine,
    gopher_recordings: list[str],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The default `train_student` on Gopher's 60 Hz recordings: the policy says frame skip 1;
    `evaluate` plays it on the agent env at frame skip 1, `record_demos` and the watch page ask
    it for an action every frame, and the judge builds every source's windows at 60 steps/s, as
    its demonstrators were recorded. With `frame_skip=4` the demos are blocked into agent steps
    and the student acts at them."""
    demos = {"demos__source": "bot", "demos__episodes": gopher_recordings}
    status, trained = jobs_run(
        capsys, "train_student", game="gopher", epochs=1, timing_episodes=0, **demos
    )
    assert status == 0, trained
    assert trained["frame_skip"] == 1
    spy = Spy(monkeypatch)
    status, scored = jobs_run(
        capsys, "evaluate", game="gopher", policy=trained["policy"], episodes=1
    )
    assert status == 0, scored
    assert spy.frame_skips() == [1]
    assert spy.envs[-1].envs[0].spec.max_episode_steps == 7200  # type: ignore[attr-defined]

    before = spy.acts
    status, recorded = jobs_run(
        capsys, "record_demos", game="gopher", policy=trained["policy"], episodes=1, seed=7
    )
    assert status == 0, recorded
    factory = make_session_factory(configured)
    with factory() as session:
        episode = session.get(Episode, recorded["episode_ids"][0])
        assert episode is not None and episode.fps == gopher.FPS
        assert spy.acts - before == episode.steps
        actor = load_policy_actor(session, get_settings(), GAMES["gopher"], trained["policy"])
        assert actor.ticks_per_decision == 1

    judged: dict[str, Any] = {}
    judge_sources = agents.judge.judge_sources

    def spy_judge(human: Demonstrations, sources: dict[str, Demonstrations], **kwargs: Any) -> Any:
        judged.update(human=human, sources=sources)
        return judge_sources(human, sources, **kwargs)

    monkeypatch.setattr(agents.judge, "judge_sources", spy_judge)
    status, result = jobs_run(
        capsys, "judge", game="gopher", policies=[trained["policy"]], bots=["heuristic"],
        episodes=1, window_s=5, bootstrap=10, **demos,
    )  # fmt: skip
    assert status == 0, result
    assert result["frame_skip"] == 1
    every = [*judged["human"], *(e for source in judged["sources"].values() for e in source)]
    assert {steps_per_second(episode) for episode in every} == {gopher.FPS}

    status, blocked = jobs_run(
        capsys, "train_student", game="gopher", epochs=1, timing_episodes=0, frame_skip=4, **demos
    )
    assert status == 0, blocked
    assert blocked["frame_skip"] == 4
    with factory() as session:
        assert load_stored_policy(session, get_settings(), blocked["policy"]).frame_skip == 4
    status, refused = jobs_run(capsys, "train_student", game="apple", frame_skip=4, epochs=1)
    assert status != 0 and "frame_skip" in str(refused) and "[1]" in str(refused)


@pytest.fixture(autouse=True)
def _fresh_settings() -> Iterator[None]:
    yield
    get_settings.cache_clear()

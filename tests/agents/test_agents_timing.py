"""Students that carry time: the default student holds keys and waits as its demonstrator does,
where the paper's Markov student jitters; the context is carried, reset and saved."""

from __future__ import annotations

from functools import cache
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents import timing
from agents.behaviour import behaviour
from agents.demonstrations import Demonstrations, record, record_policy
from agents.distill import DistillConfig, train
from agents.evaluate import evaluate_policy
from agents.policy import Policy, load_policy, save_policy

HOLD_STEPS = 6
REACTION_STEPS = 8


def timed_player(episode_number: int) -> Any:
    """A scripted Apple player with a known hold and reaction: after each apple appears it keeps
    doing what it did for `REACTION_STEPS` steps, then heads for the apple, choosing its move
    toward it every `HOLD_STEPS` steps and holding it in between (standing still once there)."""
    state = {"apple": -1, "wait": 0, "held": 4, "left": 0}

    def act(observation: Any, info: Any) -> int:
        if info["apple_index"] != state["apple"]:
            state["apple"], state["wait"], state["left"] = info["apple_index"], REACTION_STEPS, 0
        if state["wait"] > 0:
            state["wait"] -= 1
            return state["held"]
        if state["left"] == 0:
            (avatar_x, avatar_y), (apple_x, apple_y) = info["avatar"], info["apple"]
            dx = int(np.sign(apple_x - avatar_x)) if abs(apple_x - avatar_x) > 4 else 0
            dy = int(np.sign(apple_y - avatar_y)) if abs(apple_y - avatar_y) > 4 else 0
            state["held"], state["left"] = (dy + 1) * 3 + (dx + 1), HOLD_STEPS
        state["left"] -= 1
        return state["held"]

    return act


@cache
def demos() -> Demonstrations:
    env = gym.make("humanlike/Apple-v0")
    try:
        return record(env, "apple", "bot", timed_player, num_episodes=12, seed=40,
                      seed_every_episode=True, id_prefix="timed")  # fmt: skip
    finally:
        env.close()


@cache
def student(design: str) -> Policy:
    torch.set_num_threads(1)
    config = DistillConfig(epochs=60, hidden_sizes=(128, 128), timing=design, device="cpu")
    return train(config, demos()).policy


def in_time(source: Demonstrations) -> dict[str, float]:
    stats = behaviour(source)
    return {
        "changes": stats["action_changes_per_s"].mean,
        "hold": stats["hold_s"].quantiles[0.5],
        "reaction": stats["reaction_s"].quantiles[0.5],
    }


def test_the_default_student_is_timed() -> None:
    assert DistillConfig().timing == "hold"
    with pytest.raises(ValueError, match="timing must be one of"):
        DistillConfig(timing="sometimes")


def test_the_default_student_holds_and_reacts_as_its_scripted_demonstrator() -> None:
    person = in_time(demos())
    # Holds of HOLD_STEPS or more (a move chosen again runs on), reactions of REACTION_STEPS.
    assert person["hold"] >= HOLD_STEPS / 30
    assert person["reaction"] == pytest.approx(REACTION_STEPS / 30, abs=2 / 30)
    timed = in_time(record_policy(student("hold"), "humanlike/Apple-v0", 6, seed=900))
    for name, value in timed.items():
        assert 0.75 * person[name] <= value <= 1.33 * person[name], (name, timed, person)
    # The paper's Markov student, on the same demos: it changes action several times as often,
    # holds a key a step or two, and turns to a new apple at once.
    markov = in_time(record_policy(student("markov"), "humanlike/Apple-v0", 6, seed=900))
    assert markov["changes"] > 2 * person["changes"], (markov, person)
    assert markov["hold"] < 0.5 * person["hold"] and markov["reaction"] < 0.5 * person["reaction"]


def test_a_timed_student_plays_the_batched_env_resetting_its_context_per_episode() -> None:
    policy = student("hold")
    # 7 episodes on 3 envs: rows start new episodes at different steps.
    summary = evaluate_policy(policy, "apple", 7, num_envs=3, seed=5)
    assert summary.episodes == 7 and summary.average > 2
    state = policy._timed_state
    assert state is not None and len(state.previous) == 3
    policy.start_episodes(np.array([True, False, False]))
    assert state.previous[0] == timing.NO_ACTION and state.held[0] == 0
    assert state.previous[1] != timing.NO_ACTION
    policy.reset()
    assert policy._timed_state is None


def test_a_timed_policy_file_keeps_its_design_and_is_no_teacher(tmp_path: Any) -> None:
    path = save_policy(student("hold"), tmp_path / "timed.pt")
    loaded = load_policy(path, game="apple")
    assert loaded.timing == {"design": "hold", "observation_scale": 1.0, "max_hold_steps": 120}
    observations = np.stack([demos()[0].observations[0]] * 4)
    loaded.seed(3)
    first = [loaded.act(observations).tolist() for _ in range(5)]
    loaded.reset()
    loaded.seed(3)
    assert [loaded.act(observations).tolist() for _ in range(5)] == first
    with pytest.raises(ValueError, match="timed student"):
        loaded.outputs(observations)


def test_the_context_is_what_the_person_was_doing_and_had_seen_before_each_step() -> None:
    actions = np.array([4, 4, 5, 5, 5, 1, 2, 2])
    episodes = np.array([0, 0, 0, 0, 0, 0, 1, 1])
    observations = np.zeros((8, 8), np.float32)
    observations[3:, 2] = 0.5  # a new apple at step 3 of the first episode
    previous, held, since = timing.demo_context("apple", observations, actions, episodes)
    assert previous.tolist() == [-1, 4, 4, 5, 5, 5, -1, 2]
    assert held.tolist() == [0, 1, 2, 1, 2, 3, 0, 1]
    assert since.tolist() == [0, 1, 2, 0, 1, 2, 0, 1]
    context = timing.hold_features(previous, held, since, 9)
    assert context.shape == (8, 13)
    assert context[1, 4] == 1.0 and context[0, :9].sum() == 0.0
    assert context[5, 9] == pytest.approx(3 / timing.MAX_HOLD_STEPS)
    assert context[5, 11] == pytest.approx(2 / timing.MAX_HOLD_STEPS)
    # Acting, the state counts the same from the observations it is given.
    state = timing.TimedState.fresh("apple", 9, 1)
    seen = []
    for step in range(6):
        seen.append(state.context(observations[step : step + 1])[0, 11] * timing.MAX_HOLD_STEPS)
        state.advance(actions[step : step + 1])
    assert np.round(seen).tolist() == [0, 1, 2, 0, 1, 2]


def test_the_hold_designs_distribution_sums_to_one_and_the_teacher_cuts_only_bad_holds() -> None:
    generator = torch.Generator().manual_seed(0)
    outputs = torch.randn(5, 10, generator=generator, requires_grad=True)
    previous = torch.tensor([-1, 0, 3, 8, 4])
    log_probs = timing.action_log_probs(outputs, previous, "hold")
    assert torch.allclose(log_probs.exp().sum(dim=1), torch.ones(5), atol=1e-6)
    # Keeping is σ(−h), whatever the action logits say.
    keep = torch.sigmoid(-outputs[1:, 0])
    assert torch.allclose(log_probs[torch.arange(1, 5), previous[1:]].exp(), keep, atol=1e-6)
    # A sharp teacher whose best action is the held one in rows 1 and 2, another in rows 3, 4.
    teacher_q = torch.zeros(5, 9)
    teacher_q[1, 0] = teacher_q[2, 3] = teacher_q[3, 1] = teacher_q[4, 7] = 1.0
    human = torch.tensor([2, 0, 3, 1, 4])
    loss = timing.timed_loss(outputs, previous, human, teacher_q, 1.0, 0.01, "hold")
    (gradient,) = torch.autograd.grad(loss, outputs)
    # It leaves alone a hold it agrees with, and pushes to change one it does not (a larger
    # change logit h lowers the loss), always telling where to go.
    assert torch.allclose(gradient[1:3, 0], torch.zeros(2), atol=1e-6)
    assert (gradient[3:, 0] < 0).all()
    assert gradient[1:, 1:].abs().sum() > 0

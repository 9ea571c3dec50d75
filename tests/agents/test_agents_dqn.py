"""The DQN teacher (agents.dqn): schedule, buffer, targets, a tiny run that learns, and a run
stopped and resumed from its checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium import spaces
from torch import nn

from agents.dqn import (
    DQNConfig,
    NStepTransitions,
    ReplayBuffer,
    apple_config,
    gopher_config,
    linear_schedule,
    td_targets,
    train,
)
from agents.evaluate import evaluate_policy
from agents.policy import Policy
from agents.training import Checkpoint, Progress

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _episode_length(rewards: list[float], infos: list[dict]) -> float:
    return float(len(rewards))


def test_linear_epsilon_schedule() -> None:
    assert linear_schedule(1.0, 0.1, 100, 0) == 1.0
    assert linear_schedule(1.0, 0.1, 100, 50) == pytest.approx(0.55)
    assert linear_schedule(1.0, 0.1, 100, 100) == pytest.approx(0.1)
    assert linear_schedule(1.0, 0.1, 100, 10_000) == pytest.approx(0.1)


def test_paper_presets() -> None:
    apple, gopher = apple_config(), gopher_config()
    assert (apple.start_epsilon, apple.end_epsilon, apple.buffer_size) == (1.0, 0.1, 200_000)
    assert (gopher.start_epsilon, gopher.end_epsilon, gopher.buffer_size) == (1.0, 0.01, 10**6)
    assert gopher.env_id == "humanlike/Gopher-v0" and apple.env_id == "humanlike/Apple-v0"


def test_replay_buffer_keeps_the_latest_transitions() -> None:
    space = spaces.Box(0, 255, shape=(2,), dtype=np.uint8)
    buffer = ReplayBuffer(capacity=5, observation_space=space, device=torch.device("cpu"))
    for start in (0, 3):
        count = 3 if start == 0 else 4
        values = np.arange(start, start + count)
        observations = np.stack([values, values], axis=1).astype(np.uint8)
        buffer.add(observations, observations + 1, values, values * 1.0, values % 2)
    assert buffer.size == 5
    assert buffer.observations.dtype == torch.uint8
    assert sorted(buffer.actions.tolist()) == [2, 3, 4, 5, 6]
    sampled = buffer.sample(64, torch.Generator().manual_seed(0))
    observations, actions, rewards, next_observations, discounts = sampled
    torch.testing.assert_close(observations[:, 0].long(), actions)
    torch.testing.assert_close(next_observations[:, 0].long(), actions + 1)
    torch.testing.assert_close(rewards, actions.float())
    torch.testing.assert_close(discounts, (actions % 2).float())


def _steps_of_one_game(
    n: int, rewards: list[float], ends: str
) -> tuple[list[tuple[np.ndarray, ...]], NStepTransitions]:
    """Feed one game's steps (observation t is [t]) through `NStepTransitions`; the last step
    terminates, truncates or (ends="none") neither. Returns what each step let out, and the
    transitions object."""
    transitions = NStepTransitions(n, gamma=0.5, num_envs=1)
    out = []
    for t, reward in enumerate(rewards):
        last = t == len(rewards) - 1
        out.append(
            transitions.add(
                observations=np.array([[t]]),
                actions=np.array([t % 3]),
                rewards=np.array([reward]),
                next_observations=np.array([[t + 1]]),
                terminated=np.array([last and ends == "terminated"]),
                truncated=np.array([last and ends == "truncated"]),
                valid=np.array([True]),
            )
        )
    return out, transitions


def test_n_step_transitions_sum_n_rewards_and_bootstrap_with_gamma_to_the_n() -> None:
    out, transitions = _steps_of_one_game(3, [1.0, 2.0, 4.0, 8.0, 16.0], ends="none")
    assert [len(actions) for _, actions, *_ in out] == [0, 0, 1, 1, 1]
    observations, actions, returns, next_observations, discounts = (
        np.concatenate(column) for column in zip(*out, strict=True)
    )
    assert observations[:, 0].tolist() == [0, 1, 2]
    assert actions.tolist() == [0, 1, 2]
    assert returns.tolist() == [
        1 + 0.5 * 2 + 0.25 * 4,
        2 + 0.5 * 4 + 0.25 * 8,
        4 + 0.5 * 8 + 0.25 * 16,
    ]
    assert next_observations[:, 0].tolist() == [3, 4, 5]
    assert discounts.tolist() == [0.125, 0.125, 0.125]
    assert [len(queue) for queue in transitions.state()] == [2]  # steps 3 and 4 wait


@pytest.mark.parametrize(("ends", "bootstrap"), [("terminated", False), ("truncated", True)])
def test_an_episode_end_lets_the_whole_queue_out_with_shorter_sums(
    ends: str, bootstrap: bool
) -> None:
    out, transitions = _steps_of_one_game(3, [1.0, 2.0, 4.0, 8.0], ends=ends)
    assert [len(actions) for _, actions, *_ in out] == [0, 0, 1, 3]
    observations, _, returns, next_observations, discounts = out[-1]
    # The last step's queue held steps 1, 2, 3: sums of 3, 2 and 1 rewards, all from s_4.
    assert observations[:, 0].tolist() == [1, 2, 3]
    assert returns.tolist() == [2 + 2 + 2, 4 + 4, 8]
    assert next_observations[:, 0].tolist() == [4, 4, 4]
    expected = [0.125, 0.25, 0.5] if bootstrap else [0.0, 0.0, 0.0]
    assert discounts.tolist() == expected
    assert transitions.state() == [[]]  # nothing is left over for the next episode


def test_n_step_queues_are_per_game_and_skip_the_reset_step() -> None:
    transitions = NStepTransitions(2, gamma=0.5, num_envs=2)
    kept = []
    for t in range(4):
        # Game 1's step 1 is the reset after an end: not a transition.
        valid = np.array([True, t != 1])
        kept.append(
            transitions.add(
                observations=np.array([[10 + t], [20 + t]]),
                actions=np.array([0, 1]),
                rewards=np.array([1.0, 10.0]),
                next_observations=np.array([[11 + t], [21 + t]]),
                terminated=np.zeros(2, dtype=bool),
                truncated=np.zeros(2, dtype=bool),
                valid=valid,
            )
        )
    observations = np.concatenate([obs for obs, *_ in kept])[:, 0].tolist()
    assert observations == [10, 11, 20, 12, 22]
    returns = np.concatenate([rets for _, _, rets, *_ in kept]).tolist()
    assert returns == [1.5, 1.5, 15.0, 1.5, 15.0]
    # Game 1's pair (20, 22) skipped step 21, so it bootstraps from s = 24 after steps 20, 22.
    nexts = np.concatenate([nxt for _, _, _, nxt, _ in kept])[:, 0].tolist()
    assert nexts == [12, 13, 23, 14, 24]
    assert [len(queue) for queue in transitions.state()] == [1, 1]


def test_one_step_transitions_are_the_valid_steps_with_gamma_or_zero() -> None:
    transitions = NStepTransitions(1, gamma=0.9, num_envs=3)
    observations, actions, returns, nexts, discounts = transitions.add(
        observations=np.array([[0], [1], [2]]),
        actions=np.array([0, 1, 2]),
        rewards=np.array([1.0, 2.0, 3.0]),
        next_observations=np.array([[5], [6], [7]]),
        terminated=np.array([False, False, True]),
        truncated=np.array([True, False, False]),
        valid=np.array([True, False, True]),
    )
    assert observations[:, 0].tolist() == [0, 2] and actions.tolist() == [0, 2]
    assert returns.tolist() == [1.0, 3.0] and nexts[:, 0].tolist() == [5, 7]
    assert discounts.tolist() == [0.9, 0.0]


class _ConstantQ(nn.Module):
    def __init__(self, values: list[float]) -> None:
        super().__init__()
        self.values = torch.tensor(values)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.values.expand(len(observations), -1)


def test_td_targets_bootstrap_from_the_target_network_unless_terminated() -> None:
    target = _ConstantQ([1.0, 5.0, 2.0])
    targets = td_targets(
        target,
        rewards=torch.tensor([1.0, 1.0]),
        next_observations=torch.zeros(2, 4),
        discounts=torch.tensor([0.9, 0.0]),
    )
    torch.testing.assert_close(targets, torch.tensor([1.0 + 0.9 * 5.0, 1.0]))


def test_double_q_targets_value_the_online_networks_choice_with_the_target_network() -> None:
    target, online = _ConstantQ([1.0, 5.0, 2.0]), _ConstantQ([0.0, 1.0, 3.0])
    targets = td_targets(
        target,
        rewards=torch.tensor([1.0, 1.0]),
        next_observations=torch.zeros(2, 4),
        discounts=torch.tensor([0.9, 0.0]),
        online_network=online,
    )
    # The online network picks action 2; the target network's value of it (2.0) is used,
    # not the target network's own maximum (5.0).
    torch.testing.assert_close(targets, torch.tensor([1.0 + 0.9 * 2.0, 1.0]))


def _cartpole_config(**overrides: object) -> DQNConfig:
    settings: dict = {
        "env_id": "CartPole-v1",
        "num_envs": 16,
        "total_steps": 24_000,
        "buffer_size": 24_000,
        "learning_rate": 1e-3,
        "batch_size": 128,
        "end_epsilon": 0.05,
        "exploration_fraction": 0.3,
        "learning_starts": 2_000,
        "target_update_interval": 2_000,
        "log_interval": 4_000,
        "device": "cpu",
    }
    return DQNConfig(**{**settings, **overrides})


def test_tiny_cartpole_run_learns_and_syncs_its_target() -> None:
    config = _cartpole_config()
    result = train(config)
    policy, history = result.policy, result.curve

    evaluation = {"env_id": "CartPole-v1", "score": _episode_length, "num_envs": 10}
    trained = evaluate_policy(policy, "cartpole", 20, **evaluation)

    class RandomActor:
        def __init__(self) -> None:
            self.rng = np.random.default_rng(0)

        def act(self, observations: np.ndarray) -> np.ndarray:
            return self.rng.integers(2, size=len(observations))

    random = evaluate_policy(RandomActor(), "cartpole", 20, **evaluation)
    assert trained.average > 3 * random.average, (trained, random)

    # One target sync every target_update_interval env steps once learning has started.
    expected_syncs = (config.total_steps - config.learning_starts) // config.target_update_interval
    assert history[-1]["target_syncs"] == expected_syncs
    assert history[-1]["env_steps"] == config.total_steps
    assert history[-1]["epsilon"] == pytest.approx(config.end_epsilon)
    assert [row["env_steps"] for row in history] == sorted(row["env_steps"] for row in history)
    assert policy.metadata["algorithm"] == "dqn"
    assert policy.game == "CartPole-v1"  # an env outside the registry goes by its id
    assert policy.metadata["hyperparameters"]["total_steps"] == config.total_steps
    assert not result.stopped and result.metrics["env_steps"] == config.total_steps


def test_progress_reports_every_row_and_should_stop_ends_the_run_early() -> None:
    seen: list[Progress] = []
    result = train(
        _cartpole_config(total_steps=8_000),
        progress=seen.append,
        should_stop=lambda: True,
    )
    assert result.stopped and len(result.curve) == 1
    (report,) = seen
    assert (report.done, report.total, report.phase) == (4_000, 8_000, "dqn")
    assert report.point == result.curve[0] and report.fraction == 0.5


def _apple_run(**overrides: object) -> DQNConfig:
    settings: dict = {
        "num_envs": 2,
        "total_steps": 3_000,
        "buffer_size": 3_000,
        "learning_starts": 500,
        "target_update_interval": 500,
        "batch_size": 32,
        "log_interval": 500,
        "device": "cpu",
    }
    return apple_config(**{**settings, **overrides})


WALL_TIME_COLUMNS = ("seconds", "steps_per_second")


def _without_wall_time(curve: list[dict[str, float]]) -> list[dict[str, float]]:
    return [{k: v for k, v in row.items() if k not in WALL_TIME_COLUMNS} for row in curve]


@pytest.mark.parametrize("n_step", [1, 3])
def test_a_stopped_run_resumed_from_its_checkpoint_ends_as_an_uninterrupted_run(
    tmp_path: Path, n_step: int
) -> None:
    config = _apple_run(n_step=n_step)
    uninterrupted = train(config)

    checkpoint = Checkpoint(tmp_path / "ckpt", every_s=0)
    blocks = iter(range(100))
    first = train(config, should_stop=lambda: next(blocks) == 1, checkpoint=checkpoint)
    assert first.stopped and len(first.curve) == 2 and checkpoint.saves >= 1
    reports: list[Progress] = []
    resumed = train(
        config, progress=reports.append, checkpoint=Checkpoint(tmp_path / "ckpt", every_s=0)
    )

    assert not resumed.stopped
    # A resume, not a seeded restart to the same end: it did only the rows after the saved two.
    assert [report.done for report in reports] == [
        row["env_steps"] for row in uninterrupted.curve[2:]
    ]
    expected = uninterrupted.policy.network.state_dict()
    weights = resumed.policy.network.state_dict()
    assert weights.keys() == expected.keys()
    assert all(torch.equal(weights[name], expected[name]) for name in expected)
    assert _without_wall_time(resumed.curve) == _without_wall_time(uninterrupted.curve)
    assert uninterrupted.curve[-1]["episodes"] >= 2  # the resumed part crossed episode ends


def test_evaluate_keeps_the_best_scored_policy() -> None:
    scores = iter([1.0, 5.0, 2.0])
    scored: list[Policy] = []

    def evaluate(policy: Policy) -> float:
        scored.append(policy)
        return next(scores)

    result = train(_apple_run(total_steps=1_500, eval_every=500), evaluate=evaluate)
    assert result.metrics["evaluations"] == [(500, 1.0), (1000, 5.0), (1500, 2.0)]
    assert result.policy is scored[1]
    assert result.policy.metadata["checkpoint"] == {"env_steps": 1000, "selection_score": 5.0}


def test_demonstrations_are_refused() -> None:
    with pytest.raises(ValueError, match="takes no demonstrations"):
        train(_apple_run(), demos=object())  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"total_steps": 0}, "total_steps must be a finite number in \\(0, "),
        ({"start_epsilon": 0.1, "end_epsilon": 0.5}, "epsilon must decay"),
        ({"exploration_fraction": 0.0}, "exploration_fraction"),
        ({"gamma": 1.5}, "gamma"),
        ({"n_step": 0}, "n_step must be a finite number in \\(0, "),
        ({"reward_scale": 0.0}, "reward_scale must be a finite number > 0"),
        ({"device": "tpu"}, "device must be one of"),
    ],
)
def test_bad_configuration_is_rejected(overrides: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        _cartpole_config(**overrides)


def test_continuous_actions_are_rejected() -> None:
    config = _cartpole_config(env_id="MountainCarContinuous-v0", total_steps=16)
    with pytest.raises(ValueError, match="needs a Discrete action space"):
        train(config)


def test_gopher_frames_option_trains_a_cnn() -> None:
    config = gopher_config(
        env_kwargs={"obs_type": "frames"},
        num_envs=2,
        total_steps=48,
        buffer_size=48,
        learning_starts=32,
        batch_size=4,
        log_interval=48,
        device="cpu",
    )
    result = train(config)
    policy, history = result.policy, result.curve
    assert policy.metadata["network"]["kind"] == "cnn"
    assert policy.observation_space.shape == (4, 84, 84)
    assert np.isfinite(history[-1]["loss"])
    frames = np.zeros((3, 4, 84, 84), dtype=np.uint8)
    assert policy.act(frames).shape == (3,)


def test_reward_scale_scales_the_stored_rewards_not_the_reported_returns(tmp_path: Path) -> None:
    """Stopped after its first block, before any update, a run's buffer holds the same play
    at every scale; only the rewards it learns from differ."""
    buffers, curves = {}, {}
    for scale in (1.0, 0.25):
        checkpoint = Checkpoint(tmp_path / f"scale-{scale}", every_s=0)
        config = _cartpole_config(reward_scale=scale, learning_starts=6_000, total_steps=8_000)
        result = train(config, should_stop=lambda: True, checkpoint=checkpoint)
        state = checkpoint.load()
        assert result.stopped and state is not None
        buffers[scale], curves[scale] = state["buffer"], result.curve
    plain, scaled = buffers[1.0], buffers[0.25]
    assert plain["size"] == scaled["size"] > 3_000  # the first block's steps, less resets
    torch.testing.assert_close(scaled["rewards"], 0.25 * plain["rewards"])
    torch.testing.assert_close(scaled["observations"], plain["observations"])
    assert curves[0.25][0]["mean_return"] == curves[1.0][0]["mean_return"] > 0

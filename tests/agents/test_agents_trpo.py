"""TRPO: conjugate gradient, the KL trust region, GAE's bootstrapping, a short Pendulum run, and
resuming a stopped run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.distributions import kl_divergence

from agents.training import Checkpoint, Progress
from agents.trpo import (
    GaussianPolicy,
    TRPOConfig,
    ValueFunction,
    compute_gae,
    conjugate_gradient,
    train,
    trpo_step,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_conjugate_gradient_solves_a_symmetric_positive_definite_system() -> None:
    generator = torch.Generator().manual_seed(0)
    factor = torch.randn(12, 12, generator=generator, dtype=torch.float64)
    matrix = factor @ factor.T + 0.5 * torch.eye(12, dtype=torch.float64)
    b = torch.randn(12, generator=generator, dtype=torch.float64)
    x = conjugate_gradient(lambda v: matrix @ v, b, iterations=50, tolerance=1e-20)
    torch.testing.assert_close(x, torch.linalg.solve(matrix, b))


@pytest.mark.parametrize("max_kl", [1e-2, 1e-4])
def test_a_trpo_step_improves_the_surrogate_within_the_kl_bound(max_kl: float) -> None:
    torch.manual_seed(0)
    policy = GaussianPolicy(obs_dim=4, act_dim=2, hidden_sizes=(16,), init_log_std=0.0)
    obs = torch.randn(512, 4)
    with torch.no_grad():
        old = policy.distribution(obs)
        actions = old.sample()
    # Actions pushed the first way are good: the step must lean towards them, but only so far.
    advantages = actions[:, 0] - actions[:, 0].mean()
    config = TRPOConfig(max_kl=max_kl)
    stats = trpo_step(policy, obs, actions, advantages, config)
    with torch.no_grad():
        new = policy.distribution(obs)
        measured_kl = kl_divergence(old, new).sum(-1).mean().item()
        ratio = torch.exp(new.log_prob(actions).sum(-1) - old.log_prob(actions).sum(-1))
        gain = (ratio * advantages).mean().item()
    assert 0.0 < measured_kl <= max_kl
    assert measured_kl == pytest.approx(stats["kl"], rel=1e-4)
    assert gain > 0 and gain == pytest.approx(stats["surrogate_gain"], rel=1e-3, abs=1e-7)


def test_gae_bootstraps_truncations_and_cuts_at_episode_ends() -> None:
    gamma, lam = 0.9, 0.5
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [0.25], [1.0]])
    # Row 0 ends an episode at its time limit (bootstrap V(final obs) = 4); rows 1-2 are the next.
    next_values = torch.tensor([[4.0], [1.0], [2.0]])
    episode_ends = torch.tensor([[True], [False], [False]])
    advantages, returns = compute_gae(rewards, values, next_values, episode_ends, gamma, lam)
    delta = rewards + gamma * next_values - values
    expected_2 = delta[2]
    expected_1 = delta[1] + gamma * lam * expected_2
    expected_0 = delta[0]  # the new episode's advantages must not leak back
    torch.testing.assert_close(advantages, torch.stack([expected_0, expected_1, expected_2]))
    torch.testing.assert_close(returns, advantages + values)


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="max_kl"):
        TRPOConfig(max_kl=0.0)
    with pytest.raises(ValueError, match="steps_per_iteration"):
        TRPOConfig(num_envs=8, steps_per_iteration=4)


def test_short_training_run_improves_on_pendulum() -> None:
    config = TRPOConfig(
        env_id="Pendulum-v1",
        num_envs=8,
        steps_per_iteration=2_000,
        total_steps=40_000,
        gamma=0.95,
        init_log_std=0.0,
        hidden_sizes=(64, 64),
        device="cpu",
    )
    seen: list[Progress] = []
    result = train(config, progress=seen.append)
    policy, metrics = result.policy, result.metrics
    kls = [progress.point["kl"] for progress in seen if progress.point is not None]
    assert [progress.done for progress in seen] == list(range(2_000, 40_001, 2_000))
    assert result.curve == [progress.point for progress in seen]
    returns = metrics["episode_returns"]
    first, last = float(np.mean(returns[:16])), float(np.mean(returns[-16:]))
    assert max(kls) <= config.max_kl
    assert last > first + 300, (first, last)
    assert policy.metadata["outputs"] == "actions"
    assert policy.act(np.zeros(3, dtype=np.float32)).shape == (1,)


def test_value_rescaling_keeps_predictions_and_standardises_the_targets() -> None:
    torch.manual_seed(0)
    value = ValueFunction(obs_dim=4, hidden_sizes=(8,))
    obs = torch.randn(64, 4)
    with torch.no_grad():
        before = value(obs)
    returns = 300.0 + 40.0 * torch.randn(64)
    value.rescale(returns)
    with torch.no_grad():
        torch.testing.assert_close(value(obs), before, rtol=1e-4, atol=1e-4)
    assert value.return_mean.item() == pytest.approx(returns.mean().item())
    assert value.return_std.item() == pytest.approx(returns.std().item())


def test_a_stopped_and_resumed_run_ends_with_the_uninterrupted_runs_policy(
    tmp_path: Path,
) -> None:
    config = TRPOConfig(
        env_id="Pendulum-v1",
        num_envs=2,
        steps_per_iteration=300,
        total_steps=1_500,
        hidden_sizes=(8,),
        value_batch_size=64,
        device="cpu",
    )
    uninterrupted = train(config)
    iterations: list[Progress] = []
    stopped = train(
        config,
        progress=iterations.append,
        should_stop=lambda: len(iterations) == 2,
        checkpoint=Checkpoint(tmp_path / "ckpt", every_s=0),
    )
    assert stopped.stopped and stopped.metrics["env_steps"] == 600
    reports: list[Progress] = []
    resumed = train(
        config, progress=reports.append, checkpoint=Checkpoint(tmp_path / "ckpt", every_s=0)
    )
    assert not resumed.stopped and resumed.metrics["env_steps"] == 1_500
    # A resume, not a seeded restart to the same end: it ran only the iterations after the two.
    assert [report.done for report in reports] == [900, 1_200, 1_500]
    assert resumed.metrics["episode_returns"] == uninterrupted.metrics["episode_returns"]
    np.testing.assert_equal(resumed.curve, uninterrupted.curve)
    expected = uninterrupted.policy.network.state_dict()
    for name, tensor in resumed.policy.network.state_dict().items():
        assert torch.equal(tensor, expected[name]), name

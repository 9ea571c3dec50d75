"""DDPG: soft target updates, the replay ring, a short run that learns Pendulum, keeping the best
evaluated actor, and layer-normalised networks."""

from __future__ import annotations

import copy
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from agents.ddpg import Critic, DDPGConfig, DDPGGradients, PackedReplayBuffer, train
from agents.fast_mlp import FlatAdam, FlatParameters, MLPPasses, soft_update
from agents.networks import build_network, mlp_spec
from agents.policy import Policy, load_policy, save_policy
from agents.training import Checkpoint, Progress
from tests.action_envs import ACTION_REWARD_ID

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_soft_update_moves_targets_a_fraction_tau_towards_the_source() -> None:
    source_net, target_net = nn.Linear(3, 2), nn.Linear(3, 2)
    before = [param.detach().clone() for param in target_net.parameters()]
    source, target = FlatParameters(source_net), FlatParameters(target_net)
    soft_update(target, source, tau=0.1)
    pairs = zip(before, target_net.parameters(), source_net.parameters(), strict=True)
    for old, new, learned in pairs:
        torch.testing.assert_close(new, 0.1 * learned + 0.9 * old)
    soft_update(target, source, tau=1.0)
    for new, learned in zip(target_net.parameters(), source_net.parameters(), strict=True):
        torch.testing.assert_close(new, learned)


def test_flat_parameters_view_the_weights_and_flat_adam_steps_as_torch_adam() -> None:
    torch.manual_seed(0)
    reference = nn.Sequential(nn.Linear(4, 8), nn.LayerNorm(8), nn.ReLU(), nn.Linear(8, 2))
    flat_net = copy.deepcopy(reference)
    flat = FlatParameters(flat_net)
    # The module's parameters are views of the flat tensor.
    assert flat_net[0].weight.data_ptr() == flat.data.data_ptr()
    torch_adam = torch.optim.Adam(reference.parameters(), lr=1e-2)
    ours = FlatAdam(flat, lr=1e-2)
    initial = flat.data.clone()
    for step in range(5):
        inputs = torch.randn(16, 4, generator=torch.Generator().manual_seed(step))
        torch_adam.zero_grad()
        reference(inputs).square().mean().backward()
        flat_net.zero_grad()
        flat_net(inputs).square().mean().backward()
        torch_adam.step()
        ours.step(torch.cat([param.grad.reshape(-1) for param in flat_net.parameters()]))
    for learned, expected in zip(flat_net.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(learned, expected)
    assert not torch.allclose(flat.data, initial)  # both stepped: the comparison is not vacuous


@pytest.mark.parametrize(
    ("hidden_sizes", "layer_norm", "output_activation", "input_scale"),
    [((8, 8), True, "tanh", 1.0), ((8, 8), False, None, 1.0), ((6,), True, None, 0.5)],
)
def test_mlp_passes_give_autograds_gradients(
    hidden_sizes: tuple[int, ...],
    layer_norm: bool,
    output_activation: str | None,
    input_scale: float,
) -> None:
    torch.manual_seed(0)
    spec = mlp_spec(
        5,
        3,
        hidden_sizes,
        input_scale=input_scale,
        layer_norm=layer_norm,
        output_activation=output_activation,
    )
    network = build_network(spec)
    inputs = torch.randn(32, 5, requires_grad=True)
    grad_outputs = torch.randn(32, 3)
    outputs = network(inputs)
    outputs.backward(grad_outputs)
    expected = torch.cat([param.grad.reshape(-1) for param in network.parameters()])

    passes = MLPPasses(network)
    with torch.no_grad():
        manual_outputs, tape = passes.forward(inputs)
        input_grad, parameter_grad = passes.backward(
            tape, manual_outputs, grad_outputs, input_grad=True
        )
    torch.testing.assert_close(manual_outputs, outputs)
    torch.testing.assert_close(input_grad, inputs.grad)
    torch.testing.assert_close(parameter_grad, expected)
    assert parameter_grad.abs().min() < parameter_grad.abs().max()  # not all zeros or constant


def test_mlp_passes_refuse_dropout() -> None:
    with pytest.raises(ValueError, match="dropout"):
        MLPPasses(build_network(mlp_spec(4, 2, (8,), dropout=0.5)))


def _ddpg_networks(seed: int = 0) -> tuple[nn.Module, Critic, nn.Module, Critic]:
    torch.manual_seed(seed)
    actor = build_network(mlp_spec(6, 2, (16, 16), output_activation="tanh", layer_norm=True))
    critic = Critic(6, 2, (16, 16), layer_norm=True)
    actor_target, critic_target = copy.deepcopy(actor), copy.deepcopy(critic)
    with torch.no_grad():  # targets that differ from the learned networks, as after training
        for param in [*actor_target.parameters(), *critic_target.parameters()]:
            param.add_(0.1 * torch.randn_like(param))
    return actor, critic, actor_target, critic_target


def _replay_rows(batch: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    obs, next_obs = (
        torch.randn(batch, 6, generator=generator),
        torch.randn(batch, 6, generator=generator),
    )
    actions = torch.rand(batch, 2, generator=generator) * 2 - 1
    rewards = torch.randn(batch, 1, generator=generator)
    terminated = (torch.rand(batch, 1, generator=generator) < 0.3).float()
    return torch.cat([obs, actions, rewards, next_obs, terminated], dim=1)


@pytest.mark.parametrize("action_smoothness", [0.0, 0.7])
def test_ddpg_gradients_are_the_gradients_of_ddpgs_losses(action_smoothness: float) -> None:
    actor, critic, actor_target, critic_target = _ddpg_networks()
    widths = (6, 2, 1, 6, 1)
    gradients = DDPGGradients(
        actor, critic, actor_target, critic_target, widths, 0.9, action_smoothness
    )
    rows = _replay_rows(64, seed=1)
    obs, actions, rewards, next_obs, terminated = torch.split(rows, widths, dim=1)

    with torch.no_grad():
        target = rewards[:, 0] + 0.9 * (1 - terminated[:, 0]) * critic_target(
            next_obs, actor_target(next_obs)
        )
    critic_loss = nn.functional.mse_loss(critic(obs, actions), target)
    critic_loss.backward()
    expected_critic = torch.cat([param.grad.reshape(-1) for param in critic.parameters()])
    loss, critic_gradient = gradients.critic_loss_and_gradient(rows)
    torch.testing.assert_close(loss, critic_loss.detach())
    torch.testing.assert_close(critic_gradient, expected_critic)

    actor_loss = -critic(obs, actor(obs)).mean()
    if action_smoothness:
        change = actor(obs) - actor(next_obs)
        actor_loss = actor_loss + action_smoothness * change.square().sum(-1).mean()
    actor_grads = torch.autograd.grad(actor_loss, list(actor.parameters()))
    expected_actor = torch.cat([grad.reshape(-1) for grad in actor_grads])
    torch.testing.assert_close(gradients.actor_gradient(rows), expected_actor)


def test_compiled_ddpg_gradients_follow_the_weights_as_they_change() -> None:
    actor, critic, actor_target, critic_target = _ddpg_networks()
    widths = (6, 2, 1, 6, 1)
    gradients = DDPGGradients(actor, critic, actor_target, critic_target, widths, 0.99, 0.0)
    compiled_critic = torch.compile(gradients.critic_loss_and_gradient, dynamic=False)
    compiled_actor = torch.compile(gradients.actor_gradient, dynamic=False)
    critic_flat, actor_flat = FlatParameters(critic), FlatParameters(actor)
    critic_target_flat, actor_target_flat = (
        FlatParameters(critic_target),
        FlatParameters(actor_target),
    )
    critic_optimizer, actor_optimizer = FlatAdam(critic_flat, 1e-2), FlatAdam(actor_flat, 1e-2)
    for step in range(3):
        rows = _replay_rows(32, seed=step)
        loss, critic_gradient = compiled_critic(rows)
        eager_loss, eager_critic_gradient = gradients.critic_loss_and_gradient(rows)
        torch.testing.assert_close(loss, eager_loss)
        torch.testing.assert_close(critic_gradient, eager_critic_gradient)
        critic_optimizer.step(critic_gradient)
        actor_gradient = compiled_actor(rows)
        torch.testing.assert_close(actor_gradient, gradients.actor_gradient(rows))
        # The weights move between calls, the targets' too: a compiled function that froze any
        # of them would drift apart from the eager one.
        actor_optimizer.step(actor_gradient)
        soft_update(critic_target_flat, critic_flat, 0.3)
        soft_update(actor_target_flat, actor_flat, 0.3)


def test_replay_buffer_overwrites_the_oldest_transitions() -> None:
    buffer = PackedReplayBuffer(capacity=5, obs_dim=1, act_dim=1, device=torch.device("cpu"))
    for start in (0, 3, 6):
        values = np.arange(start, start + 3, dtype=np.float32)
        buffer.add(values[:, None], values[:, None], values, values[:, None], values > 7)
    assert buffer.size == 5
    _, _, stored_rewards, _, _ = torch.split(buffer.rows, buffer.widths, dim=-1)
    assert sorted(stored_rewards[:, 0].tolist()) == [4.0, 5.0, 6.0, 7.0, 8.0]
    batches = buffer.sample(64, batches=3)
    assert batches.shape == (3, 64, 5)
    for batch in batches:
        obs, actions, rewards, next_obs, terminated = torch.split(batch, buffer.widths, dim=-1)
        torch.testing.assert_close(obs, rewards)
        torch.testing.assert_close(actions, rewards)
        torch.testing.assert_close(next_obs, rewards)
        torch.testing.assert_close(terminated, (rewards > 7).float())


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="tau"):
        DDPGConfig(tau=0.0)
    with pytest.raises(ValueError, match="batch_size"):
        DDPGConfig(batch_size=0)
    with pytest.raises(ValueError, match="exploration_bias"):
        DDPGConfig(exploration_bias=(0.0, 1.5))


def _mean_return(policy: Policy, episodes: int = 4) -> float:
    env = gym.make("Pendulum-v1")
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=100 + episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy.act(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def test_short_training_run_learns_to_swing_up_the_pendulum() -> None:
    config = DDPGConfig(
        env_id="Pendulum-v1",
        num_envs=4,
        total_steps=6_000,
        learning_starts=1_000,
        batch_size=128,
        gradient_steps=4,
        hidden_sizes=(64, 64),
        critic_lr=1e-3,
        device="cpu",
    )
    untrained = train(DDPGConfig(**{**config.__dict__, "total_steps": 4})).policy
    result = train(config)
    policy, metrics = result.policy, result.metrics
    assert metrics["env_steps"] == 6_000 and not result.stopped
    assert metrics["gradient_updates"] == 4 * (6_000 - 1_000) // 4
    assert policy.metadata["algorithm"] == "ddpg" and policy.metadata["outputs"] == "actions"
    untrained_return, trained_return = _mean_return(untrained), _mean_return(policy)
    assert trained_return > untrained_return + 300, (untrained_return, trained_return)
    assert trained_return > -700


def test_training_returns_the_best_evaluated_actor_not_the_last() -> None:
    config = DDPGConfig(
        env_id="Pendulum-v1",
        num_envs=2,
        total_steps=1_000,
        learning_starts=200,
        batch_size=32,
        hidden_sizes=(16,),
        eval_every=300,
        device="cpu",
    )
    scores = iter([1.0, 5.0, 2.0, 3.0])
    seen: list[dict[str, torch.Tensor]] = []

    def evaluate(policy: Policy) -> float:
        seen.append({key: value.clone() for key, value in policy.network.state_dict().items()})
        return next(scores)

    result = train(config, evaluate=evaluate)
    policy, metrics = result.policy, result.metrics
    # Every 300 env steps, then once at the end (1,000 steps).
    assert [steps for steps, _ in metrics["evaluations"]] == [300, 600, 900, 1_000]
    assert metrics["best_evaluation"] == (600, 5.0)
    # The actor kept learning after its best evaluation, and the returned one is the best.
    assert not torch.equal(seen[1]["layers.1.weight"], seen[3]["layers.1.weight"])
    for key, value in policy.network.state_dict().items():
        torch.testing.assert_close(value, seen[1][key])
    # Its file says which iterate it is and what it scored.
    assert policy.metadata["checkpoint"] == {"env_steps": 600, "selection_score": 5.0}


def _tiny_layer_normalised_config(total_steps: int) -> DDPGConfig:
    return DDPGConfig(
        env_id="Pendulum-v1",
        num_envs=2,
        total_steps=total_steps,
        learning_starts=200,
        batch_size=32,
        hidden_sizes=(16, 16),
        layer_norm=True,
        device="cpu",
    )


def test_layer_normalised_networks_train_and_round_trip(tmp_path: Path) -> None:
    config = _tiny_layer_normalised_config(total_steps=400)
    policy = train(config).policy
    assert sum(isinstance(module, nn.LayerNorm) for module in policy.network.modules()) == 2
    save_policy(policy, tmp_path / "ddpg.pt")
    loaded = load_policy(tmp_path / "ddpg.pt")
    observations = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    np.testing.assert_allclose(loaded.act(observations), policy.act(observations), rtol=1e-6)


def test_action_smoothness_makes_consecutive_actions_closer() -> None:
    config = DDPGConfig(
        env_id="Pendulum-v1",
        num_envs=4,
        total_steps=2_000,
        learning_starts=400,
        batch_size=64,
        gradient_steps=4,
        hidden_sizes=(32, 32),
        device="cpu",
    )
    smooth_config = DDPGConfig(**{**config.__dict__, "action_smoothness": 100.0})
    env = gym.make("Pendulum-v1")
    observations = [env.reset(seed=7)[0]]
    for _ in range(200):  # one fixed trajectory of random actions to compare the actors on
        observations.append(env.step(env.action_space.sample())[0])
    states = np.stack(observations).astype(np.float32)

    def mean_squared_change(policy: Policy) -> float:
        actions = policy.act(states)
        return float(np.mean(np.square(np.diff(actions, axis=0))))

    plain_change = mean_squared_change(train(config).policy)
    smooth_change = mean_squared_change(train(smooth_config).policy)
    assert smooth_change < 0.5 * plain_change, (smooth_change, plain_change)
    with pytest.raises(ValueError, match="action_smoothness"):
        DDPGConfig(action_smoothness=-1.0)


def test_compiled_updates_train_the_same_actor_as_eager_ones() -> None:
    config = _tiny_layer_normalised_config(total_steps=300)
    eager_result = train(config)
    compiled_result = train(DDPGConfig(**{**config.__dict__, "compile_updates": True}))
    eager, eager_metrics = eager_result.policy, eager_result.metrics
    compiled, compiled_metrics = compiled_result.policy, compiled_result.metrics
    assert eager_metrics["compile_s"] == 0.0 < compiled_metrics["compile_s"]
    assert compiled_metrics["gradient_updates"] == eager_metrics["gradient_updates"] == 50
    untrained = train(DDPGConfig(**{**config.__dict__, "total_steps": 4})).policy
    observations = np.random.default_rng(0).normal(size=(16, 3)).astype(np.float32)
    # Fused kernels round differently, so the two drift apart by rounding only: far less than
    # fifty updates moved either from its start.
    drift = np.abs(compiled.act(observations) - eager.act(observations)).max()
    learned = np.abs(eager.act(observations) - untrained.act(observations)).max()
    assert drift < 1e-3 < learned, (drift, learned)


def test_warm_up_noise_adds_the_biased_exploration_noise_to_the_random_actions() -> None:
    # Every step is warm-up (no learning): the mean executed action is the warm-up's, 0 for
    # uniform actions, about 0.4 once noise of mean 0.5 is added and the sum clipped to [-1, 1].
    # Ten episodes of 100 steps per car, each followed by its NEXT_STEP reset step.
    def mean_warm_up_action(warm_up_noise: bool) -> float:
        config = DDPGConfig(
            env_id=ACTION_REWARD_ID,
            num_envs=4,
            total_steps=4_040,
            learning_starts=4_040,
            hidden_sizes=(8,),
            exploration_noise=0.2,
            exploration_bias=(0.5,),
            warm_up_noise=warm_up_noise,
            device="cpu",
        )
        metrics = train(config).metrics
        assert metrics["gradient_updates"] == 0 and len(metrics["episode_returns"]) == 40
        return float(np.mean(metrics["episode_returns"])) / 100

    assert mean_warm_up_action(False) == pytest.approx(0.0, abs=0.05)
    assert mean_warm_up_action(True) == pytest.approx(0.4, abs=0.05)


def _resumable_config() -> DDPGConfig:
    return DDPGConfig(
        env_id="Pendulum-v1",
        num_envs=2,
        total_steps=1_000,
        learning_starts=300,
        batch_size=16,
        gradient_steps=2,
        hidden_sizes=(8,),
        layer_norm=True,
        exploration_bias=(0.3,),
        warm_up_noise=True,
        eval_every=400,
        device="cpu",
    )


def _scores(policy: Policy) -> float:
    """A deterministic score of a policy that depends on its weights."""
    return float(np.sum(policy.act(np.ones((1, 3), np.float32))))


def test_progress_reports_one_point_per_block_and_the_curve_keeps_them() -> None:
    seen: list[Progress] = []
    result = train(_resumable_config(), progress=seen.append)
    # 500 vector steps: a point every 100 of them.
    assert [progress.done for progress in seen] == [200, 400, 600, 800, 1_000]
    assert all(progress.phase == "ddpg" and progress.total == 1_000 for progress in seen)
    assert result.curve == [progress.point for progress in seen]
    assert result.curve[-1]["env_steps"] == 1_000.0
    assert not np.isnan(result.curve[-1]["critic_loss"])


def test_a_stopped_and_resumed_run_ends_with_the_uninterrupted_runs_policy(
    tmp_path: Path,
) -> None:
    config = _resumable_config()
    uninterrupted = train(config, evaluate=_scores)
    checkpoint = Checkpoint(tmp_path / "ckpt", every_s=0)
    points: list[Progress] = []
    stopped = train(
        config,
        progress=points.append,
        should_stop=lambda: len(points) == 2,
        checkpoint=checkpoint,
        evaluate=_scores,
    )
    assert stopped.stopped and stopped.metrics["env_steps"] == 400
    assert [steps for steps, _ in stopped.metrics["evaluations"]] == [400]
    resumed = train(config, checkpoint=Checkpoint(tmp_path / "ckpt", every_s=0), evaluate=_scores)
    assert not resumed.stopped
    assert resumed.metrics["evaluations"] == uninterrupted.metrics["evaluations"]
    assert resumed.metrics["episode_returns"] == uninterrupted.metrics["episode_returns"]
    assert resumed.metrics["gradient_updates"] == uninterrupted.metrics["gradient_updates"]
    np.testing.assert_equal(resumed.curve, uninterrupted.curve)  # NaN before the first episode
    expected = uninterrupted.policy.network.state_dict()
    for name, tensor in resumed.policy.network.state_dict().items():
        assert torch.equal(tensor, expected[name]), name
    with pytest.raises(ValueError, match="another configuration"):
        train(DDPGConfig(**{**config.__dict__, "seed": 1}), checkpoint=checkpoint)


def test_ddpg_takes_no_demonstrations() -> None:
    with pytest.raises(ValueError, match="no demonstrations"):
        train(_resumable_config(), demos=object())  # type: ignore[arg-type]

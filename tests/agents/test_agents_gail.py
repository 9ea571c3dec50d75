"""GAIL and hybrid GAIL: the weighted Eq. (1), the sign of the reward, episode ends, short runs,
keeping the best evaluated student, resuming a stopped run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.demonstrations import Demonstrations, Episode, record_bot, record_policy
from agents.gail import (
    Discriminator,
    GAILConfig,
    PairBatch,
    absorbing_value,
    behaviour_cloning_warm_start,
    demonstration_pairs,
    gradient_penalty,
    hybrid_discriminator_loss,
    learned_rewards,
    pairs_with_absorbing,
    train,
)
from agents.policy import Policy
from agents.training import Checkpoint, Progress
from agents.trpo import TRPO, GaussianPolicy, Rollout, TRPOConfig
from games import GAMES
from tests.action_envs import ACTION_MATCHING_ID, untrained_gaussian_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")

OBS_DIM, ACT_DIM = 3, 1


def _discriminator(seed: int = 0) -> Discriminator:
    torch.manual_seed(seed)
    return Discriminator(OBS_DIM, ACT_DIM, (16,), np.zeros(OBS_DIM), np.ones(OBS_DIM))


def _pairs(count: int, action: float, seed: int, absorbing: int = 0) -> PairBatch:
    generator = torch.Generator().manual_seed(seed)
    obs = torch.randn(count, OBS_DIM, generator=generator)
    actions = action + 0.1 * torch.randn(count, ACT_DIM, generator=generator)
    terminated = np.zeros(count, dtype=bool)
    terminated[:absorbing] = True
    return pairs_with_absorbing(obs.numpy(), actions.numpy(), terminated)


def _loss_and_input_grads(
    alpha: float, teacher: PairBatch, human: PairBatch
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    discriminator = _discriminator()
    teacher = PairBatch(teacher.obs.clone().requires_grad_(), teacher.actions, teacher.absorbing)
    human = PairBatch(human.obs.clone().requires_grad_(), human.actions, human.absorbing)
    loss = hybrid_discriminator_loss(discriminator, _pairs(32, 0.0, 1), teacher, human, alpha)
    loss.backward()
    return loss.detach(), teacher.obs.grad, human.obs.grad


def test_alpha_one_ignores_the_human_samples() -> None:
    teacher = _pairs(32, 0.8, seed=2)
    loss_a, teacher_grad, human_grad = _loss_and_input_grads(1.0, teacher, _pairs(32, -0.8, 3))
    loss_b, _, _ = _loss_and_input_grads(1.0, teacher, _pairs(32, 5.0, 4))
    torch.testing.assert_close(loss_a, loss_b)
    assert human_grad is None or not human_grad.any()
    assert teacher_grad.abs().sum() > 0


def test_alpha_zero_ignores_the_rl_samples() -> None:
    human = _pairs(32, -0.8, seed=3)
    loss_a, teacher_grad, human_grad = _loss_and_input_grads(0.0, _pairs(32, 0.8, 2), human)
    loss_b, _, _ = _loss_and_input_grads(0.0, _pairs(32, -7.0, 5), human)
    torch.testing.assert_close(loss_a, loss_b)
    assert teacher_grad is None or not teacher_grad.any()
    assert human_grad.abs().sum() > 0


def test_hybrid_loss_weighs_both_sources_in_every_batch() -> None:
    discriminator = _discriminator()
    policy, teacher, human = _pairs(32, 0.0, 1), _pairs(16, 0.8, 2), _pairs(48, -0.8, 3)
    alpha = 0.3

    def mean_log(pairs: PairBatch, of_policy: bool) -> torch.Tensor:
        probability = torch.sigmoid(discriminator.logits(pairs))
        return torch.log(probability if of_policy else 1.0 - probability).mean()

    objective = (
        mean_log(policy, True)
        + alpha * mean_log(teacher, False)
        + (1 - alpha) * mean_log(human, False)
    )
    loss = hybrid_discriminator_loss(discriminator, policy, teacher, human, alpha)
    torch.testing.assert_close(loss, -objective)
    with pytest.raises(ValueError, match="human demonstrations"):
        hybrid_discriminator_loss(discriminator, policy, teacher, None, alpha)


def test_discriminator_is_high_for_the_policy_and_rewards_demonstrated_pairs() -> None:
    discriminator = _discriminator()
    optimizer = torch.optim.Adam(discriminator.parameters(), lr=1e-2)
    policy, human = _pairs(256, 0.9, seed=1), _pairs(256, -0.9, seed=2)
    for _ in range(200):
        loss = hybrid_discriminator_loss(discriminator, policy, None, human, alpha=0.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    fresh_policy, fresh_human = _pairs(64, 0.9, seed=3), _pairs(64, -0.9, seed=4)
    with torch.no_grad():
        assert torch.sigmoid(discriminator.logits(fresh_policy)).mean() > 0.9
        assert torch.sigmoid(discriminator.logits(fresh_human)).mean() < 0.1
    assert (learned_rewards(discriminator, fresh_human, clip=10.0) > 0).all()
    assert (learned_rewards(discriminator, fresh_policy, clip=10.0) < 0).all()
    assert learned_rewards(discriminator, fresh_policy, clip=0.5).min() >= -0.5


def test_gradient_penalty_of_a_linear_discriminator_is_its_slope_off_one() -> None:
    # ℓ = w·x + b has the gradient w everywhere: the penalty is (‖w‖ − 1)² per weighted source.
    torch.manual_seed(0)
    discriminator = Discriminator(OBS_DIM, ACT_DIM, (), np.zeros(OBS_DIM), np.ones(OBS_DIM))
    slope = discriminator.net.layers[-1].weight.detach().norm().item()
    policy, teacher, human = _pairs(64, 0.0, 1), _pairs(64, 0.5, 2), _pairs(64, -0.5, 3)
    generator = torch.Generator().manual_seed(0)
    for alpha, sources in ((0.5, (teacher, human)), (1.0, (teacher, None))):
        penalty = gradient_penalty(discriminator, policy, *sources, alpha, generator)
        assert penalty.item() == pytest.approx((slope - 1.0) ** 2, rel=1e-5)
    with pytest.raises(ValueError, match="as many"):
        gradient_penalty(discriminator, policy, _pairs(8, 0.5, 2), None, 1.0, generator)
    with pytest.raises(ValueError, match="gradient_penalty"):
        GAILConfig(gradient_penalty=-1.0)


def _slope_after_training(weight: float) -> float:
    """Mean ‖∇ℓ‖ between two separable sources after training the discriminator on them."""
    discriminator = _discriminator(seed=0)
    optimizer = torch.optim.Adam(discriminator.parameters(), lr=1e-2)
    policy, teacher = _pairs(256, 0.8, 1), _pairs(256, -0.8, 2)
    generator = torch.Generator().manual_seed(0)
    for _ in range(300):
        loss = hybrid_discriminator_loss(discriminator, policy, teacher, None, 1.0)
        if weight > 0:
            loss = loss + weight * gradient_penalty(
                discriminator, policy, teacher, None, 1.0, generator
            )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    mix = torch.rand((256, 1), generator=generator)
    points = mix * discriminator.features(policy) + (1 - mix) * discriminator.features(teacher)
    points.requires_grad_(True)
    (gradient,) = torch.autograd.grad(discriminator.logits_of_features(points).sum(), points)
    return gradient.norm(dim=-1).mean().item()


def test_gradient_penalty_is_taken_on_the_segments_between_policy_and_demonstrators() -> None:
    # A discriminator with a hidden layer: its gradient differs from point to point, so the
    # penalty tells where it was taken (a linear one has one gradient everywhere).
    discriminator = _discriminator(3)
    policy, teacher, human = _pairs(16, 0.8, 1), _pairs(16, -0.8, 2), _pairs(16, 0.0, 3)
    alpha = 0.3
    got = gradient_penalty(
        discriminator, policy, teacher, human, alpha, torch.Generator().manual_seed(5)
    )
    draws = torch.Generator().manual_seed(5)
    expected = torch.zeros(())
    policy_features = discriminator.features(policy)
    for weight, source in ((alpha, teacher), (1.0 - alpha, human)):
        mix = torch.rand((16, 1), generator=draws)
        points = mix * policy_features + (1.0 - mix) * discriminator.features(source)
        points = points.detach().requires_grad_(True)
        (gradient,) = torch.autograd.grad(discriminator.logits_of_features(points).sum(), points)
        expected = expected + weight * (gradient.norm(dim=-1) - 1.0).square().mean()
    torch.testing.assert_close(got, expected)
    # The points are drawn from the generator given, not from torch's global one.
    torch.manual_seed(0)
    again = gradient_penalty(
        discriminator, policy, teacher, human, alpha, torch.Generator().manual_seed(5)
    )
    torch.testing.assert_close(again, got)
    other = gradient_penalty(
        discriminator, policy, teacher, human, alpha, torch.Generator().manual_seed(6)
    )
    assert not torch.allclose(other, got)


def test_gradient_penalty_keeps_a_separating_discriminator_smooth() -> None:
    unpenalised, penalised = _slope_after_training(0.0), _slope_after_training(10.0)
    assert unpenalised > 3.0  # free to sharpen into a step between the two sources
    assert penalised == pytest.approx(1.0, abs=0.3)


def test_each_termination_adds_one_absorbing_pair() -> None:
    pairs = _pairs(10, 0.0, seed=1, absorbing=3)
    assert len(pairs) == 13
    assert pairs.absorbing.tolist() == [0.0] * 10 + [1.0] * 3
    assert not pairs.obs[10:].any() and not pairs.actions[10:].any()


def _train_absorbing(policy_crashes: bool) -> float:
    discriminator = _discriminator()
    optimizer = torch.optim.Adam(discriminator.parameters(), lr=1e-2)
    crashing, steady = _pairs(200, 0.0, seed=1, absorbing=20), _pairs(200, 0.0, seed=2)
    policy, human = (crashing, steady) if policy_crashes else (steady, crashing)
    for _ in range(200):
        loss = hybrid_discriminator_loss(discriminator, policy, None, human, alpha=0.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return absorbing_value(discriminator, gamma=0.9, clip=10.0)


def test_crashing_is_worth_what_the_demonstrators_crashes_are_worth() -> None:
    # Same pairs on both sides; only the terminations differ. The absorbing state's value is
    # learned: negative when only the student crashes, positive when only the demonstrator does.
    assert _train_absorbing(policy_crashes=True) < -1.0
    assert _train_absorbing(policy_crashes=False) > 1.0


def test_an_undecided_discriminator_gives_no_reason_to_die_early_or_live_long() -> None:
    discriminator = _discriminator()
    with torch.no_grad():
        for param in discriminator.parameters():
            param.zero_()
    pairs = _pairs(8, 0.3, seed=1)
    assert not learned_rewards(discriminator, pairs, clip=10.0).any()
    assert absorbing_value(discriminator, gamma=0.99, clip=10.0) == 0.0


def test_terminations_bootstrap_the_absorbing_value_and_truncations_the_next_value() -> None:
    space = gym.spaces.Box(-1.0, 1.0, (OBS_DIM,), np.float32)
    config = TRPOConfig(env_id="Pendulum-v1", num_envs=2, gamma=0.9, gae_lambda=1.0, device="cpu")
    learner = TRPO(config, space, gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32))
    with torch.no_grad():  # V(s) = 5 everywhere
        for param in learner.value.parameters():
            param.zero_()
        learner.value.net.layers[-1].bias.fill_(5.0)
    shape = (1, 2)
    rollout = Rollout(
        obs=np.zeros((*shape, OBS_DIM), np.float32),
        actions=np.zeros((*shape, ACT_DIM), np.float32),
        env_rewards=np.zeros(shape, np.float32),
        next_obs=np.zeros((*shape, OBS_DIM), np.float32),
        terminated=np.array([[True, False]]),
        truncated=np.array([[False, True]]),
        valid=np.ones(shape, bool),
        episode_returns=[],
    )
    rewards = np.array([[1.0, 1.0]], np.float32)
    _, returns = learner.advantages(rollout, rewards, terminal_value=-20.0)
    torch.testing.assert_close(returns, torch.tensor([[1.0 + 0.9 * -20.0, 1.0 + 0.9 * 5.0]]))


def test_demonstration_pairs_read_the_teachers_executed_actions_in_the_unit_box() -> None:
    env = gym.make(ACTION_MATCHING_ID)
    teacher = untrained_gaussian_policy(ACTION_MATCHING_ID)
    demos = record_policy(teacher, ACTION_MATCHING_ID, 2, action_noise=0.3)
    pairs = demonstration_pairs(demos, env.action_space)
    assert len(pairs) == 2 * 50 and not pairs.absorbing.any()  # time limits, no crash
    assert pairs.obs.dtype == pairs.actions.dtype == torch.float32
    transitions = demos.transitions()
    # The env's bounds are the unit box: the actions are read as executed, up to rounding.
    np.testing.assert_allclose(pairs.actions.numpy(), transitions.actions, atol=1e-6)


def _demos(actions: np.ndarray, name: str, game: str = ACTION_MATCHING_ID) -> Demonstrations:
    """One episode of the given actions on constant zero observations, ended by its time limit."""
    count = len(actions)
    truncations = np.zeros(count, bool)
    truncations[-1] = True
    episode = Episode(
        id=f"{game}-{name}",
        game=game,
        source="bot",
        observations=np.zeros((count + 1, 2), np.float32),
        actions=actions.astype(np.float32),
        rewards=np.zeros(count),
        terminations=np.zeros(count, bool),
        truncations=truncations,
    )
    return Demonstrations((episode,))


def _gaussian_demos(mean: float, seed: int, count: int = 2_000) -> Demonstrations:
    actions = np.random.default_rng(seed).normal(mean, 0.3, (count, 1)).clip(-1.0, 1.0)
    return _demos(actions, name=f"gaussian{mean:+}-seed{seed}")


def _student_mean_action(alpha: float, teacher: Demonstrations, human: Demonstrations) -> float:
    config = GAILConfig(
        alpha=alpha,
        trpo=TRPOConfig(
            env_id=ACTION_MATCHING_ID,
            num_envs=4,
            steps_per_iteration=1_000,
            total_steps=10_000,
            gamma=0.9,
            hidden_sizes=(16,),
            device="cpu",
        ),
    )
    result = train(config, human, teacher_demos=teacher)
    policy, metrics = result.policy, result.metrics
    assert metrics["env_steps"] == 10_000
    assert policy.metadata["alpha"] == alpha
    return float(policy.act(np.zeros(2, np.float32))[0])


def test_gail_and_hybrid_gail_students_follow_their_demonstrators() -> None:
    # The RL teacher drives around +0.4, the human around -0.4; the student starts at 0. Plain
    # GAIL (α = 0) must imitate the human, α = 1 the teacher, and the α = 0.5 hybrid the
    # mixture of the two, in between.
    teacher, human = _gaussian_demos(0.4, seed=0), _gaussian_demos(-0.4, seed=1)
    human_student = _student_mean_action(0.0, teacher, human)
    hybrid_student = _student_mean_action(0.5, teacher, human)
    teacher_student = _student_mean_action(1.0, teacher, human)
    assert human_student == pytest.approx(-0.4, abs=0.15)
    assert teacher_student == pytest.approx(0.4, abs=0.15)
    assert human_student + 0.15 < hybrid_student < teacher_student - 0.15


def test_behaviour_cloning_warm_start_fits_the_alpha_weighted_demonstrators() -> None:
    teacher, human = _gaussian_demos(0.4, seed=0), _gaussian_demos(-0.4, seed=1)
    policy = GaussianPolicy(obs_dim=2, act_dim=1, hidden_sizes=(16,), init_log_std=0.0)
    config = GAILConfig(alpha=0.75, bc_warm_start_steps=300)
    space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    teacher_pairs, human_pairs = (demonstration_pairs(demos, space) for demos in (teacher, human))
    teacher_actions, human_actions = (demos[0].actions for demos in (teacher, human))
    generator = torch.Generator().manual_seed(0)
    behaviour_cloning_warm_start(policy, teacher_pairs, human_pairs, config, generator)
    with torch.no_grad():
        mean = policy.mean(torch.zeros(1, 2)).item()
    # The α-weighted squared error is least at the α-weighted mean of the two sources' actions.
    expected = 0.75 * float(teacher_actions.mean()) + 0.25 * float(human_actions.mean())
    assert mean == pytest.approx(expected, abs=0.05)
    # σ is the residuals' α-weighted RMS around that mean (about 0.46 here, not the initial 1).
    variance = 0.75 * float(np.mean(np.square(teacher_actions - mean))) + 0.25 * float(
        np.mean(np.square(human_actions - mean))
    )
    assert policy.log_std.exp().item() == pytest.approx(variance**0.5, rel=1e-3)


def test_train_refuses_missing_demonstrations_and_bad_alpha() -> None:
    with pytest.raises(ValueError, match="alpha"):
        GAILConfig(alpha=1.5)
    config = GAILConfig(alpha=0.5, trpo=TRPOConfig(env_id="Pendulum-v1", device="cpu"))
    with pytest.raises(ValueError, match="teacher demonstrations"):
        train(config, _gaussian_demos(0.0, seed=0, count=10), teacher_demos=None)
    with pytest.raises(ValueError, match="human demonstrations"):
        train(config, None, teacher_demos=_gaussian_demos(0.0, seed=0, count=10))
    with pytest.raises(ValueError, match="do not fit"):
        train(GAILConfig(trpo=config.trpo), _gaussian_demos(0.0, seed=0, count=10))


def _train_with_scripted_scores(
    scores: list[float],
    total_steps: int,
    bc_warm_start_steps: int = 0,
    eval_every: int = 2_000,
    policy_averaging: float = 0.0,
    hidden_sizes: tuple[int, ...] = (8,),
) -> tuple[Policy, dict[str, Any], list[float]]:
    """Train on the action-matching env, evaluated every `eval_every` steps with `scores` in
    turn; also returns the mean action of each evaluated policy."""
    config = GAILConfig(
        eval_every=eval_every,
        bc_warm_start_steps=bc_warm_start_steps,
        policy_averaging=policy_averaging,
        trpo=TRPOConfig(
            env_id=ACTION_MATCHING_ID,
            num_envs=2,
            steps_per_iteration=1_000,
            total_steps=total_steps,
            hidden_sizes=hidden_sizes,
            device="cpu",
        ),
    )
    remaining = iter(scores)
    actions: list[float] = []

    def evaluate(policy: Policy) -> float:
        actions.append(float(policy.act(np.zeros(2, np.float32))[0]))
        return next(remaining)

    result = train(config, _gaussian_demos(0.4, seed=0), evaluate=evaluate)
    return result.policy, result.metrics, actions


def test_training_returns_the_best_evaluated_student_not_the_last() -> None:
    policy, metrics, actions = _train_with_scripted_scores([1.0, 4.0, 2.0, 3.0], 7_000)
    # Every 2,000 env steps, then once at the end (7,000 steps).
    assert [steps for steps, _ in metrics["evaluations"]] == [2_000, 4_000, 6_000, 7_000]
    assert metrics["best_evaluation"] == (4_000, 4.0)
    assert actions[1] != actions[3]  # the student moved on after its best evaluation
    assert float(policy.act(np.zeros(2, np.float32))[0]) == actions[1]


def test_a_warm_start_is_a_candidate_and_can_be_the_student_kept() -> None:
    policy, metrics, actions = _train_with_scripted_scores(
        [5.0, 1.0, 2.0], 4_000, bc_warm_start_steps=200
    )
    assert [steps for steps, _ in metrics["evaluations"]] == [0, 2_000, 4_000]
    assert metrics["best_evaluation"] == (0, 5.0)
    # The cloned start already acts like the demonstrator (its mean action, 0.4).
    assert actions[0] == pytest.approx(0.4, abs=0.1)
    assert float(policy.act(np.zeros(2, np.float32))[0]) == actions[0]
    assert policy.metadata["checkpoint"] == {"env_steps": 0, "selection_score": 5.0}


def test_an_averaged_student_is_the_moving_average_of_the_iterates() -> None:
    # A linear mean network (no hidden layer): its action at s = 0 is its bias, so the average
    # of the weights acts as the average of the iterates' actions. Averaging changes nothing
    # of the training, so the run without it shows the iterates the average follows.
    scores = [0.0] * 7
    _, _, iterates = _train_with_scripted_scores(
        scores, 6_000, bc_warm_start_steps=100, eval_every=1_000, hidden_sizes=()
    )
    _, _, averaged = _train_with_scripted_scores(
        scores,
        6_000,
        bc_warm_start_steps=100,
        eval_every=1_000,
        policy_averaging=0.6,
        hidden_sizes=(),
    )
    expected = [iterates[0]]
    for action in iterates[1:]:
        expected.append(0.6 * expected[-1] + 0.4 * action)
    assert len(iterates) == 7  # the warm start and six iterations of 1,000 steps
    assert averaged == pytest.approx(expected, abs=1e-6)
    assert max(abs(a - b) for a, b in zip(averaged[1:], iterates[1:], strict=True)) > 1e-3
    with pytest.raises(ValueError, match="policy_averaging"):
        GAILConfig(policy_averaging=1.0)


def _hybrid_config() -> GAILConfig:
    return GAILConfig(
        alpha=0.5,
        bc_warm_start_steps=20,
        gradient_penalty=1.0,
        policy_averaging=0.5,
        eval_every=400,
        discriminator_batch_size=64,
        trpo=TRPOConfig(
            env_id=ACTION_MATCHING_ID,
            num_envs=2,
            steps_per_iteration=200,
            total_steps=1_000,
            hidden_sizes=(8,),
            value_batch_size=64,
            device="cpu",
        ),
    )


def _score(policy: Policy) -> float:
    return float(policy.act(np.zeros(2, np.float32))[0])


def test_a_stopped_and_resumed_hybrid_ends_with_the_uninterrupted_runs_policy(
    tmp_path: Path,
) -> None:
    config = _hybrid_config()
    human, teacher = _gaussian_demos(-0.4, seed=1, count=300), _gaussian_demos(0.4, 0, 300)
    uninterrupted = train(config, human, teacher_demos=teacher, evaluate=_score)
    iterations: list[Progress] = []
    stopped = train(
        config,
        human,
        teacher_demos=teacher,
        progress=iterations.append,
        should_stop=lambda: len(iterations) == 2,
        checkpoint=Checkpoint(tmp_path / "ckpt", every_s=0),
        evaluate=_score,
    )
    assert stopped.stopped and stopped.metrics["env_steps"] == 400
    assert [iteration.phase for iteration in iterations] == ["gail", "gail"]
    reports: list[Progress] = []
    resumed = train(
        config,
        human,
        teacher_demos=teacher,
        progress=reports.append,
        checkpoint=Checkpoint(tmp_path / "ckpt", every_s=0),
        evaluate=_score,
    )
    assert not resumed.stopped and resumed.metrics["env_steps"] == 1_000
    # A resume, not a seeded restart to the same end: no warm start again, only the last three
    # iterations.
    assert [(report.phase, report.done) for report in reports] == [
        ("gail", 600),
        ("gail", 800),
        ("gail", 1_000),
    ]
    assert resumed.metrics["evaluations"] == uninterrupted.metrics["evaluations"]
    assert resumed.metrics["bc_loss"] == uninterrupted.metrics["bc_loss"]
    np.testing.assert_equal(resumed.curve, uninterrupted.curve)
    expected = uninterrupted.policy.network.state_dict()
    for name, tensor in resumed.policy.network.state_dict().items():
        assert torch.equal(tensor, expected[name]), name
    # The policy lists the episodes of both demonstrators it imitated, the human's first.
    assert resumed.policy.metadata["demo_episode_ids"] == human.episode_ids + teacher.episode_ids


def test_bot_demonstrations_take_the_envs_kwargs_and_the_bot_drives_the_same() -> None:
    """The racer's nearest_obstacles only appends features: the bot's demonstrations carry them
    and its actions (it reads the first 65 features and the info) stay the same."""
    racer = GAMES["racer"]
    plain = record_bot(racer, "humanlike", num_episodes=1, seed=4)
    extended = record_bot(
        racer, "humanlike", num_episodes=1, seed=4, env_kwargs={"nearest_obstacles": 2}
    )
    plain_steps, extended_steps = plain.transitions(), extended.transitions()
    assert plain_steps.observations.shape[1] == 65
    assert extended_steps.observations.shape == (len(plain_steps.observations), 69)
    np.testing.assert_array_equal(extended_steps.observations[:, :65], plain_steps.observations)
    np.testing.assert_array_equal(extended_steps.actions, plain_steps.actions)
    assert extended.scores() == plain.scores()

"""The hybrid student's loss L_mix and its training loop (agents.distill), stopped and resumed."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from gymnasium import spaces

from agents.demonstrations import Demonstrations, Episode, record_bot
from agents.distill import (
    DistillConfig,
    mixed_loss,
    mixed_target_actions,
    split_demo_frames,
    train,
)
from agents.networks import build_network, mlp_spec
from agents.policy import Policy, make_policy
from agents.training import Checkpoint, Progress
from games import GAMES

pytestmark = pytest.mark.usefixtures("one_torch_thread")

NUM_ACTIONS = 5


def _batch(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    logits = torch.randn(32, NUM_ACTIONS, generator=generator)
    human_actions = torch.randint(NUM_ACTIONS, (32,), generator=generator)
    teacher_q = 3 * torch.randn(32, NUM_ACTIONS, generator=generator)
    return logits, human_actions, teacher_q


def test_alpha_zero_is_cross_entropy_on_human_actions() -> None:
    logits, human_actions, teacher_q = _batch()
    loss = mixed_loss(logits, human_actions, teacher_q, alpha=0.0, temperature=2.0)
    torch.testing.assert_close(loss, F.cross_entropy(logits, human_actions))


def test_alpha_one_is_cross_entropy_on_softened_teacher() -> None:
    logits, human_actions, teacher_q = _batch()
    for temperature in (0.5, 1.0, 4.0):
        loss = mixed_loss(logits, human_actions, teacher_q, alpha=1.0, temperature=temperature)
        soft_labels = torch.softmax(teacher_q / temperature, dim=1)
        torch.testing.assert_close(loss, F.cross_entropy(logits, soft_labels))


def test_intermediate_alpha_mixes_both_terms_linearly() -> None:
    logits, human_actions, teacher_q = _batch(1)
    human = mixed_loss(logits, human_actions, teacher_q, alpha=0.0, temperature=1.0)
    teacher = mixed_loss(logits, human_actions, teacher_q, alpha=1.0, temperature=1.0)
    mixed = mixed_loss(logits, human_actions, teacher_q, alpha=0.3, temperature=1.0)
    torch.testing.assert_close(mixed, 0.3 * teacher + 0.7 * human)


def test_small_temperature_approaches_teacher_argmax() -> None:
    logits, human_actions, teacher_q = _batch(2)
    hard = F.cross_entropy(logits, teacher_q.argmax(dim=1))
    gaps = [
        abs(mixed_loss(logits, human_actions, teacher_q, 1.0, temperature).item() - hard.item())
        for temperature in (10.0, 1.0, 0.1, 1e-3)
    ]
    assert gaps == sorted(gaps, reverse=True)
    assert gaps[-1] < 1e-4 < gaps[0]


def test_no_gradient_reaches_the_teacher_outputs() -> None:
    logits, human_actions, teacher_q = _batch(3)
    logits.requires_grad_(True)
    teacher_q.requires_grad_(True)
    mixed_loss(logits, human_actions, teacher_q, alpha=0.9, temperature=1.0).backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0
    assert teacher_q.grad is None


@pytest.mark.parametrize("alpha", [-0.1, 1.5, math.nan, math.inf, "0.5", None])
def test_bad_alpha_is_rejected(alpha: object) -> None:
    logits, human_actions, teacher_q = _batch()
    with pytest.raises(ValueError, match="alpha must be a finite number in \\[0, 1\\]"):
        mixed_loss(logits, human_actions, teacher_q, alpha=alpha, temperature=1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="alpha"):
        DistillConfig(alpha=alpha)  # type: ignore[arg-type]


@pytest.mark.parametrize("temperature", [0.0, -1.0, math.nan, math.inf])
def test_bad_temperature_is_rejected(temperature: float) -> None:
    logits, human_actions, teacher_q = _batch()
    with pytest.raises(ValueError, match="temperature must be a finite number > 0"):
        mixed_loss(logits, human_actions, teacher_q, alpha=0.5, temperature=temperature)
    with pytest.raises(ValueError, match="temperature"):
        DistillConfig(temperature=temperature)


def _demonstrations(
    observations: np.ndarray, actions: np.ndarray, game: str = "toy"
) -> Demonstrations:
    """One episode of these frames (its final observation repeats the last one)."""
    steps = len(actions)
    episode = Episode(
        id="a",
        game=game,
        source="human",
        observations=np.concatenate([observations, observations[-1:]]),
        actions=actions,
        rewards=np.zeros(steps),
        terminations=np.zeros(steps, dtype=bool),
        truncations=np.arange(steps) == steps - 1,
    )
    return Demonstrations((episode,))


def _toy_demos(frames: int = 960) -> tuple[np.ndarray, np.ndarray, Policy]:
    """Demos where the human's action is the quadrant of (x, y), and a random teacher."""
    rng = np.random.default_rng(0)
    observations = rng.uniform(-1, 1, size=(frames, 4)).astype(np.float32)
    actions = (observations[:, 0] > 0).astype(np.int64) * 2 + (observations[:, 1] > 0)
    spec = mlp_spec(input_dim=4, output_dim=NUM_ACTIONS, hidden_sizes=(16,))
    torch.manual_seed(1)
    teacher = make_policy(
        build_network(spec),
        game="toy",
        env_id="Toy-v0",
        observation_space=spaces.Box(-1, 1, shape=(4,), dtype=np.float32),
        action_space=spaces.Discrete(NUM_ACTIONS),
        algorithm="dqn",
        outputs="q_values",
        network_spec=spec,
        hyperparameters={},
    )
    return observations, actions, teacher


def test_training_leaves_the_teacher_untouched_and_keeps_best_checkpoint() -> None:
    observations, actions, teacher = _toy_demos()
    before = {name: tensor.clone() for name, tensor in teacher.network.state_dict().items()}
    config = DistillConfig(
        alpha=0.0, epochs=8, learning_rate=3e-3, hidden_sizes=(32,), device="cpu", timing="markov"
    )
    result = train(config, _demonstrations(observations, actions), teacher=teacher)
    student, history = result.policy, result.curve

    for name, tensor in teacher.network.state_dict().items():
        torch.testing.assert_close(tensor, before[name])
    assert all(parameter.grad is None for parameter in teacher.network.parameters())

    # The student kept is the epoch with the best test accuracy, on the same split distill used.
    _, test_index = split_demo_frames(len(observations), config.test_fraction, config.seed)
    predicted = student.outputs(observations[test_index]).argmax(dim=1).numpy()
    kept_accuracy = float(np.mean(predicted == actions[test_index]))
    assert kept_accuracy == pytest.approx(max(row["test_accuracy"] for row in history))
    assert kept_accuracy > 0.8  # a learnable rule is learnt: chance is 1/4

    assert len(history) == config.epochs
    assert student.metadata["algorithm"] == "distill"
    assert student.metadata["outputs"] == "logits"
    assert student.metadata["alpha"] == 0.0 and student.metadata["temperature"] == 1.0
    assert student.metadata["demo_episode_ids"] == ["a"]
    assert student.metadata["network"]["dropout"] == 0.5


def test_alpha_one_student_follows_the_teacher_not_the_human() -> None:
    observations, actions, teacher = _toy_demos()
    config = DistillConfig(
        alpha=1.0,
        temperature=0.05,
        epochs=8,
        learning_rate=3e-3,
        hidden_sizes=(32,),
        device="cpu",
        timing="markov",
    )
    result = train(config, _demonstrations(observations, actions), teacher=teacher)
    student, history = result.policy, result.curve
    teacher_actions = teacher.act(observations)
    student_actions = student.outputs(observations).argmax(dim=1).numpy()
    assert np.mean(student_actions == teacher_actions) > 0.8
    assert history[-1]["teacher_agreement"] > history[-1]["human_agreement"]


def _reference_targets(
    human_actions: np.ndarray, teacher_q: np.ndarray, alpha: float, temperature: float
) -> np.ndarray:
    """argmax of α · softmax(Q/T) + (1 − α) · onehot(human action), in NumPy."""
    scaled = teacher_q / temperature
    soft = np.exp(scaled - scaled.max(axis=1, keepdims=True))
    soft /= soft.sum(axis=1, keepdims=True)
    onehot = np.eye(teacher_q.shape[1])[human_actions]
    return np.argmax(alpha * soft + (1.0 - alpha) * onehot, axis=1)


def test_the_hybrid_label_is_the_argmax_of_the_mix_at_temperature_t() -> None:
    # One state, human action 0, the teacher prefers action 1 by a margin of 1. At α = 0.6 a
    # sharp teacher (small T) outvotes the human; a soft one (large T, or T = 1) does not.
    teacher_q = torch.tensor([[0.0, 1.0, 0.0, 0.0, 0.0]])
    human = torch.tensor([0])
    assert mixed_target_actions(human, teacher_q, 0.6, 0.01).tolist() == [1]
    assert mixed_target_actions(human, teacher_q, 0.6, 1.0).tolist() == [0]
    assert mixed_target_actions(human, teacher_q, 0.6, 100.0).tolist() == [0]
    assert mixed_target_actions(human, teacher_q, 0.0, 0.01).tolist() == [0]
    assert mixed_target_actions(human, teacher_q, 1.0, 100.0).tolist() == [1]
    _, human_actions, teacher_q = _batch(4)
    for alpha in (0.1, 0.3, 0.7, 0.9):  # not 0.5: a sharp teacher there ties with the human
        for temperature in (0.2, 1.0, 5.0):
            expected = _reference_targets(
                human_actions.numpy(), teacher_q.numpy(), alpha, temperature
            )
            got = mixed_target_actions(human_actions, teacher_q, alpha, temperature).numpy()
            np.testing.assert_array_equal(got, expected, err_msg=f"α={alpha} T={temperature}")


def test_a_hybrids_test_accuracy_is_measured_against_the_mixed_label_at_t() -> None:
    observations, actions, teacher = _toy_demos()
    config = DistillConfig(
        alpha=0.7,
        temperature=0.05,
        epochs=1,
        learning_rate=3e-3,
        hidden_sizes=(32,),
        device="cpu",
        timing="markov",
    )
    result = train(config, _demonstrations(observations, actions), teacher=teacher)
    _, test_index = split_demo_frames(len(observations), config.test_fraction, config.seed)
    teacher_q = teacher.outputs(observations[test_index]).numpy()
    human = actions[test_index]
    targets = _reference_targets(human, teacher_q, config.alpha, config.temperature)
    # T matters on this test set: at T = 1 the label would be another one on some frames.
    assert np.any(targets != _reference_targets(human, teacher_q, config.alpha, 1.0))
    predicted = result.policy.outputs(observations[test_index]).argmax(dim=1).numpy()
    (row,) = result.curve
    assert row["test_accuracy"] == pytest.approx(float(np.mean(predicted == targets)))
    assert row["human_agreement"] == pytest.approx(float(np.mean(predicted == human)))


def test_split_matches_paper_sizes() -> None:
    train_index, test_index = split_demo_frames(16_000, DistillConfig().test_fraction, seed=0)
    assert (len(train_index), len(test_index)) == (14_500, 1_500)
    assert len(np.intersect1d(train_index, test_index)) == 0


def test_mismatched_demos_are_rejected() -> None:
    observations, actions, teacher = _toy_demos(200)
    config = DistillConfig(epochs=1, device="cpu")
    with pytest.raises(ValueError, match="one action per observation"):
        train(
            config, _demonstrations(observations, np.stack([actions, actions], 1)), teacher=teacher
        )
    with pytest.raises(ValueError, match="the teacher reads"):
        train(config, _demonstrations(observations[:, :3], actions), teacher=teacher)
    with pytest.raises(ValueError, match="demo actions must lie in"):
        train(config, _demonstrations(observations, actions + 10), teacher=teacher)
    with pytest.raises(ValueError, match="needs a teacher"):
        train(
            DistillConfig(alpha=0.5, epochs=1, device="cpu"), _demonstrations(observations, actions)
        )


def test_behaviour_cloning_needs_no_teacher() -> None:
    demos = record_bot(GAMES["apple"], "humanlike", num_steps=1_000, seed=0)
    config = DistillConfig(alpha=0.0, epochs=2, hidden_sizes=(16,), device="cpu")
    result = train(config, demos)
    student = result.policy
    assert (student.game, student.metadata["env_id"]) == ("apple", "humanlike/Apple-v0")
    assert student.action_space == spaces.Discrete(9)
    assert "teacher" not in student.metadata["hyperparameters"]
    assert student.metadata["demo_episode_ids"] == demos.episode_ids
    assert all(math.isnan(row["teacher_agreement"]) for row in result.curve)


def _toy_run(**overrides: object) -> DistillConfig:
    settings: dict = {"alpha": 0.5, "epochs": 5, "hidden_sizes": (16,), "device": "cpu"}
    return DistillConfig(**{**settings, **overrides})


def test_progress_is_reported_per_epoch() -> None:
    observations, actions, teacher = _toy_demos(200)
    seen: list[Progress] = []
    result = train(
        _toy_run(epochs=3),
        _demonstrations(observations, actions),
        teacher=teacher,
        progress=seen.append,
    )
    assert [(report.done, report.total, report.unit) for report in seen] == [
        (1, 3, "epochs"),
        (2, 3, "epochs"),
        (3, 3, "epochs"),
    ]
    assert [report.point for report in seen] == result.curve


def test_a_stopped_run_resumed_from_its_checkpoint_ends_as_an_uninterrupted_run(
    tmp_path: Path,
) -> None:
    observations, actions, teacher = _toy_demos(400)
    demos, config = _demonstrations(observations, actions), _toy_run()
    uninterrupted = train(config, demos, teacher=teacher)

    epochs = iter(range(100))
    first = train(
        config,
        demos,
        teacher=teacher,
        should_stop=lambda: next(epochs) == 1,
        checkpoint=Checkpoint(tmp_path / "ckpt", every_s=0),
    )
    assert first.stopped and len(first.curve) == 2
    reports: list[Progress] = []
    resumed = train(
        config,
        demos,
        teacher=teacher,
        progress=reports.append,
        checkpoint=Checkpoint(tmp_path / "ckpt", every_s=0),
    )

    assert not resumed.stopped
    # A resume, not a seeded restart to the same end: it trained only the epochs after the two.
    assert [report.done for report in reports] == list(range(3, config.epochs + 1))
    expected = uninterrupted.policy.network.state_dict()
    weights = resumed.policy.network.state_dict()
    assert weights.keys() == expected.keys()
    assert all(torch.equal(weights[name], expected[name]) for name in expected)

    def without_seconds(curve: list[dict[str, float]]) -> list[dict[str, float]]:
        return [{k: v for k, v in row.items() if k != "seconds"} for row in curve]

    assert without_seconds(resumed.curve) == without_seconds(uninterrupted.curve)

"""The hybrids' weights and their checks, unit by unit: which demonstrators Eq. (1) weighs and
how much, and which α and T the distillation loss takes. Fast (no training), so the losses
mutation group runs these with the loss tests of test_agents_distill.py and test_agents_gail.py
(docs/mutation.md)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.distill import check_alpha_temperature, mixed_loss
from agents.gail import (
    Discriminator,
    PairBatch,
    gradient_penalty,
    pairs_with_absorbing,
    weighted_sources,
)


@pytest.mark.parametrize(
    ("alpha", "expected"),
    [
        (0.0, [(1.0, "human")]),
        (1.0, [(1.0, "teacher")]),
        (0.25, [(0.25, "teacher"), (0.75, "human")]),
    ],
)
def test_each_demonstrator_is_weighed_by_its_share_of_alpha(
    alpha: float, expected: list[tuple[float, str]]
) -> None:
    assert weighted_sources("teacher", "human", alpha) == expected


def test_a_demonstrator_of_zero_weight_may_be_missing() -> None:
    assert weighted_sources(None, "human", 0.0) == [(1.0, "human")]
    assert weighted_sources("teacher", None, 1.0) == [(1.0, "teacher")]


@pytest.mark.parametrize(
    ("teacher", "human", "alpha", "missing"),
    [
        (None, "human", 0.4, "teacher"),
        ("teacher", None, 0.4, "human"),
        (None, None, 1.0, "teacher"),
    ],
)
def test_a_weighed_demonstrator_that_is_missing_is_named(
    teacher: str | None, human: str | None, alpha: float, missing: str
) -> None:
    with pytest.raises(ValueError, match=f"alpha = {alpha} weighs the {missing} demonstrations"):
        weighted_sources(teacher, human, alpha)


@pytest.mark.parametrize("alpha", [0.0, 1.0, 0.5, np.float32(0.3), np.float64(1.0), 1])
def test_alpha_takes_both_ends_of_the_interval_and_numpy_numbers(alpha: float) -> None:
    check_alpha_temperature(alpha, 1.0)


@pytest.mark.parametrize("temperature", [1e-6, 1.0, 1e6, np.float32(0.5), 2])
def test_any_finite_positive_temperature_is_taken(temperature: float) -> None:
    check_alpha_temperature(0.5, temperature)


@pytest.mark.parametrize("flag", [True, False, np.bool_(True)])
def test_a_bool_is_not_an_alpha_or_a_temperature(flag: bool) -> None:
    with pytest.raises(ValueError, match="alpha must be a finite number"):
        check_alpha_temperature(flag, 1.0)
    with pytest.raises(ValueError, match="temperature must be a finite number"):
        check_alpha_temperature(0.5, flag)


def test_the_mixed_loss_is_the_per_state_mean_of_both_terms() -> None:
    # Two states, two actions, worked by hand: the student is sure of action 0 in state 0 and
    # undecided in state 1; the human took 0 then 1; the teacher's Q is (0, ln 3) in both.
    logits = torch.tensor([[np.log(3.0), 0.0], [0.0, 0.0]])
    human = torch.tensor([0, 1])
    teacher_q = torch.tensor([[0.0, np.log(3.0)], [0.0, np.log(3.0)]])
    log_p = np.log(np.array([[0.75, 0.25], [0.5, 0.5]]))
    human_term = -(log_p[0, 0] + log_p[1, 1]) / 2
    teacher_labels = np.array([0.25, 0.75])  # softmax((0, ln 3) / 1)
    teacher_term = -(teacher_labels * log_p).sum(axis=1).mean()
    loss = mixed_loss(logits, human, teacher_q, alpha=0.4, temperature=1.0)
    assert loss.item() == pytest.approx(0.4 * teacher_term + 0.6 * human_term, rel=1e-6)
    # At T = 1/2 the teacher's labels sharpen to softmax((0, 2 ln 3)) = (0.1, 0.9).
    sharp = -(np.array([0.1, 0.9]) * log_p).sum(axis=1).mean()
    loss = mixed_loss(logits, human, teacher_q, alpha=1.0, temperature=0.5)
    assert loss.item() == pytest.approx(sharp, rel=1e-5)


def _separable_pairs(count: int, action: float, seed: int) -> PairBatch:
    generator = np.random.default_rng(seed)
    obs = generator.normal(size=(count, 3)).astype(np.float32)
    actions = (action + 0.1 * generator.normal(size=(count, 1))).astype(np.float32)
    return pairs_with_absorbing(obs, actions, np.zeros(count, dtype=bool))


def test_the_gradient_penalty_reaches_the_discriminators_weights() -> None:
    # The penalty is a loss on the discriminator: it must be differentiable in its weights
    # (a gradient of a gradient), or adding it to the loss changes nothing the optimiser sees.
    torch.manual_seed(0)
    discriminator = Discriminator(3, 1, (16,), np.zeros(3), np.ones(3))
    policy, teacher = _separable_pairs(32, 0.8, 1), _separable_pairs(32, -0.8, 2)
    penalty = gradient_penalty(
        discriminator, policy, teacher, None, 1.0, torch.Generator().manual_seed(0)
    )
    assert penalty.requires_grad
    weights = list(discriminator.parameters())
    # The output layer's bias moves no gradient: unused, so allowed to be.
    got = torch.autograd.grad(penalty, weights, allow_unused=True, materialize_grads=True)
    mix = torch.rand((32, 1), generator=torch.Generator().manual_seed(0))
    points = mix * discriminator.features(policy) + (1 - mix) * discriminator.features(teacher)
    points = points.detach().requires_grad_(True)
    logits = discriminator.logits_of_features(points).sum()
    (gradient,) = torch.autograd.grad(logits, points, create_graph=True)
    reference = (gradient.norm(dim=-1) - 1.0).square().mean()
    expected = torch.autograd.grad(reference, weights, allow_unused=True, materialize_grads=True)
    assert any(grad.abs().sum() > 0 for grad in got)
    for got_grad, expected_grad in zip(got, expected, strict=True):
        torch.testing.assert_close(got_grad, expected_grad)

"""The agents' configs take any real number, NumPy scalars included, and refuse bools."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agents.ddpg import DDPGConfig
from agents.distill import DistillConfig, check_alpha_temperature
from agents.dqn import DQNConfig
from agents.gail import GAILConfig
from agents.trpo import TRPOConfig


def real(kind: Any, value: float) -> Any:
    """A NumPy scalar where the configs' annotations say float (what a sweep over np.linspace
    hands them)."""
    return kind(value)


def test_distill_takes_numpy_scalars() -> None:
    config = DistillConfig(
        alpha=real(np.float64, 0.5), temperature=real(np.float32, 0.012), device="cpu"
    )
    assert config.temperature == real(np.float32, 0.012)
    DistillConfig(alpha=real(np.int64, 1), temperature=real(np.int32, 2), device="cpu")
    check_alpha_temperature(real(np.float16, 0.25), real(np.float64, 3.0))


@pytest.mark.parametrize(
    ("alpha", "temperature"),
    [
        (True, 1.0),
        (0.5, True),
        (np.bool_(True), 1.0),
        (0.5, real(np.float32, float("nan"))),
        ("0.5", 1.0),
    ],
)
def test_distill_refuses_bools_strings_and_nan(alpha: Any, temperature: Any) -> None:
    with pytest.raises(ValueError, match="alpha|temperature"):
        DistillConfig(alpha=alpha, temperature=temperature, device="cpu")


def test_every_trainer_config_takes_numpy_scalars() -> None:
    DQNConfig(gamma=real(np.float32, 0.9), end_epsilon=real(np.float64, 0.05), device="cpu")
    DDPGConfig(tau=real(np.float32, 0.005), gamma=real(np.float64, 0.99), device="cpu")
    TRPOConfig(max_kl=real(np.float32, 0.01), gae_lambda=real(np.float32, 0.95), device="cpu")
    GAILConfig(alpha=real(np.float32, 0.5), reward_clip=real(np.float64, 10.0))

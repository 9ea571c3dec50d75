"""The agents' CUDA paths: a short DQN, DDPG, distillation and (hybrid) GAIL run on the GPU.

They run when `torch.cuda.is_available()`. Without a GPU they are skipped, saying why: "no CUDA
device on this machine; the CUDA paths run where one is". This is the suite's one exception to
"no silent skips" (docs/mutation.md, "Testing the CUDA paths"): a CPU-only machine cannot run
them, and everything else they do is tested on the CPU by the other agent tests.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents import ddpg, distill, dqn, gail
from agents.trpo import TRPOConfig
from tests.action_envs import ACTION_MATCHING_ID
from tests.agents.test_agents_distill import _demonstrations, _toy_demos
from tests.agents.test_agents_gail import _gaussian_demos

NO_CUDA = "no CUDA device on this machine; the CUDA paths run where one is"

pytestmark = [pytest.mark.cuda, pytest.mark.usefixtures("one_torch_thread")]


@pytest.fixture
def cuda() -> str:
    """The device the test trains on: "cuda", or a skip naming the missing GPU."""
    if not torch.cuda.is_available():
        pytest.skip(NO_CUDA)
    return "cuda"


def _on(policy: object, device: str) -> bool:
    network = policy.network  # type: ignore[attr-defined]
    return all(p.device.type == device for p in network.parameters())


def test_dqn_trains_on_cuda(cuda: str) -> None:
    config = dqn.DQNConfig(
        env_id="CartPole-v1",
        num_envs=4,
        total_steps=2_000,
        buffer_size=2_000,
        batch_size=64,
        learning_starts=500,
        target_update_interval=500,
        log_interval=1_000,
        device=cuda,
    )
    result = dqn.train(config)
    assert _on(result.policy, cuda)
    assert result.curve and all(math.isfinite(v) for v in result.curve[-1].values())
    action = result.policy.act(np.zeros(4, np.float32))
    assert int(action) in (0, 1)


def test_ddpg_trains_on_cuda(cuda: str) -> None:
    config = ddpg.DDPGConfig(
        env_id="Pendulum-v1",
        num_envs=2,
        total_steps=1_000,
        learning_starts=200,
        batch_size=64,
        hidden_sizes=(32, 32),
        device=cuda,
    )
    result = ddpg.train(config)
    assert _on(result.policy, cuda)
    action = np.asarray(result.policy.act(np.zeros(3, np.float32)))
    assert action.shape == (1,) and np.all(np.abs(action) <= 2.0)


def test_hybrid_distillation_trains_on_cuda(cuda: str) -> None:
    observations, actions, teacher = _toy_demos()
    config = distill.DistillConfig(
        alpha=0.7, temperature=0.5, epochs=2, hidden_sizes=(32,), device=cuda
    )
    result = distill.train(config, _demonstrations(observations, actions), teacher=teacher)
    assert _on(result.policy, cuda)
    assert len(result.curve) == 2
    assert 0.0 <= result.metrics["best_test_accuracy"] <= 1.0


def test_hybrid_gail_trains_on_cuda(cuda: str) -> None:
    config = gail.GAILConfig(
        alpha=0.5,
        trpo=TRPOConfig(
            env_id=ACTION_MATCHING_ID,
            num_envs=2,
            steps_per_iteration=500,
            total_steps=1_000,
            hidden_sizes=(16,),
            device=cuda,
        ),
    )
    human, teacher = _gaussian_demos(-0.5, seed=1, count=500), _gaussian_demos(0.5, 2, 500)
    result = gail.train(config, human, teacher_demos=teacher)
    assert result.metrics["env_steps"] == 1_000
    assert _on(result.policy, cuda)
    assert np.all(np.isfinite(result.policy.act(np.zeros(2, np.float32))))

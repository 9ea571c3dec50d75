"""The α sweep (agents.pipelines.sweep): a tiny grid end to end, CSV and PNG well formed."""

from __future__ import annotations

import csv
from pathlib import Path

import gymnasium as gym
import matplotlib.image
import numpy as np
import pytest

from agents.demonstrations import Demonstrations, Episode
from agents.distill import DistillConfig
from agents.evaluate import ScoreSummary, evaluate_policy
from agents.networks import build_network, spec_for_observations
from agents.pipelines.sweep import SWEEP_COLUMNS, SweepRow, run_sweep, smallest_alpha_beating
from agents.policy import load_policy, make_policy
from agents.training import Progress

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _episode_length(rewards: list[float], infos: list[dict]) -> float:
    return float(len(rewards))


def test_tiny_sweep_writes_csv_png_and_students(tmp_path: Path) -> None:
    envs = gym.make_vec("CartPole-v1", num_envs=1, vectorization_mode="vector_entry_point")
    rng = np.random.default_rng(0)
    observations = rng.normal(0, 0.1, size=(640, 4)).astype(np.float32)
    actions = (observations[:, 2] > 0).astype(np.int64)  # push toward the pole's lean
    spec = spec_for_observations(envs.single_observation_space, output_dim=2)
    teacher = make_policy(
        build_network(spec),
        game="cartpole",
        env_id="CartPole-v1",
        observation_space=envs.single_observation_space,
        action_space=envs.single_action_space,
        algorithm="dqn",
        outputs="q_values",
        network_spec=spec,
        hyperparameters={},
    )
    demos = Demonstrations(
        (
            Episode(
                id="demo",
                game="cartpole",
                source="human",
                observations=np.concatenate([observations, observations[-1:]]),
                actions=actions,
                rewards=np.ones(len(actions)),
                terminations=np.arange(len(actions)) == len(actions) - 1,
                truncations=np.zeros(len(actions), dtype=bool),
            ),
        )
    )
    evaluation = {"env_id": "CartPole-v1", "score": _episode_length, "num_envs": 2}
    progress: list[Progress] = []
    result = run_sweep(
        demos,
        teacher,
        alphas=[1.0],
        out_dir=tmp_path,
        references={"demonstrator": 30.0, "DQN": 100.0},
        distill_config=DistillConfig(epochs=2, hidden_sizes=(16,), device="cpu"),
        num_episodes=4,
        name="tiny",
        evaluation=evaluation,
        progress=progress.append,
    )

    with result.csv_path.open() as file:
        reader = csv.DictReader(file)
        assert tuple(reader.fieldnames or ()) == SWEEP_COLUMNS
        rows = list(reader)
    assert [float(row["alpha"]) for row in rows] == [0.0, 1.0]  # BC (α = 0) is always there
    # Each student's epochs are reported under its own phase.
    assert [(update.phase, update.done) for update in progress] == [
        ("α = 0", 1), ("α = 0", 2), ("α = 1", 1), ("α = 1", 2)
    ]  # fmt: skip
    for row, swept in zip(rows, result.rows, strict=True):
        # The CSV is the sweep's rows, every column as the result holds it.
        assert row == {key: str(value) for key, value in swept.csv_row().items()}
        # The file is the student that was scored: scored again, the same row.
        student = load_policy(tmp_path / row["policy_file"], game="cartpole")
        assert student.metadata["alpha"] == swept.alpha
        assert student.metadata["demo_episode_ids"] == ["demo"]
        assert evaluate_policy(student, "cartpole", 4, **evaluation) == swept.summary
        assert swept.summary.episodes == 4
        # CartPole scored by episode length: an episode lasts at least 8 steps.
        assert 8 <= swept.summary.min <= swept.summary.average <= swept.summary.max <= 500
        assert result.students[swept.alpha].metadata["alpha"] == swept.alpha

    assert result.png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = matplotlib.image.imread(result.png_path)
    assert image.shape[:2] == (400, 600)
    assert sorted(result.students) == [0.0, 1.0]
    assert result.bc is result.rows[0]


def _row(alpha: float, average: float) -> SweepRow:
    return SweepRow(alpha, ScoreSummary(1, average, average, average, 0.0), 1.0, 0.0, "")


def test_smallest_alpha_beating_the_demonstrator() -> None:
    rows = [_row(0.0, 17.0), _row(0.5, 12.0), _row(0.9, 22.0), _row(1.0, 40.0)]
    assert smallest_alpha_beating(rows, 18.7) is rows[2]
    assert smallest_alpha_beating(rows, 16.0) is rows[0]
    assert smallest_alpha_beating(rows, 50.0) is None


def test_empty_grid_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="grid is empty"):
        run_sweep(None, None, [], out_dir=tmp_path, references={})  # type: ignore[arg-type]

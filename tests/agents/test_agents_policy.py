"""Policy files: a saved policy loads and acts exactly as before, and says what it is."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from agents.networks import build_network, cnn_spec, mlp_spec, spec_for_observations
from agents.policy import (
    FORMAT_VERSION,
    load_policy,
    make_policy,
    read_policy_metadata,
    save_policy,
    space_from_dict,
    space_to_dict,
)


def _cartpole_policy_file(path: Path) -> tuple[Path, torch.nn.Module, gym.vector.VectorEnv]:
    envs = gym.make_vec("CartPole-v1", num_envs=8, vectorization_mode="vector_entry_point")
    spec = spec_for_observations(envs.single_observation_space, output_dim=2)
    torch.manual_seed(0)
    network = build_network(spec)
    policy = make_policy(
        network,
        game="cartpole",
        env_id="CartPole-v1",
        observation_space=envs.single_observation_space,
        action_space=envs.single_action_space,
        algorithm="dqn",
        outputs="q_values",
        network_spec=spec,
        hyperparameters={"learning_rate": 1e-3},
        demo_episode_ids=["ep-1", "ep-2"],
    )
    return save_policy(policy, path), network, envs


def test_round_trip_acts_identically_batched_and_single(tmp_path: Path) -> None:
    path, network, envs = _cartpole_policy_file(tmp_path / "policy.pt")
    policy = load_policy(path, game="cartpole")
    observations = np.random.default_rng(0).normal(size=(64, 4)).astype(np.float32)
    with torch.no_grad():
        expected = network(torch.as_tensor(observations)).argmax(dim=1).numpy()
    np.testing.assert_array_equal(policy.act(observations), expected)
    single = policy.act(observations[3])
    assert isinstance(single, int) and single == expected[3]
    for name, tensor in network.state_dict().items():
        torch.testing.assert_close(policy.network.state_dict()[name], tensor)
    policy.check_env(envs)


def test_metadata_fields(tmp_path: Path) -> None:
    path, _, _ = _cartpole_policy_file(tmp_path / "policy.pt")
    metadata = read_policy_metadata(path)
    assert metadata["format_version"] == FORMAT_VERSION
    assert metadata["game"] == "cartpole"
    assert metadata["env_id"] == "CartPole-v1"
    assert metadata["algorithm"] == "dqn"
    assert metadata["outputs"] == "q_values"
    assert metadata["action_space"] == {"type": "Discrete", "n": 2, "start": 0}
    assert metadata["observation_space"]["shape"] == [4]
    assert metadata["demo_episode_ids"] == ["ep-1", "ep-2"]
    assert metadata["hyperparameters"] == {"learning_rate": 1e-3}
    assert metadata["alpha"] is None and metadata["temperature"] is None
    assert metadata["code_version"] and metadata["code_version"] != "unknown"
    assert metadata["network"]["kind"] == "mlp"


def test_wrong_game_is_refused_by_name(tmp_path: Path) -> None:
    path, _, _ = _cartpole_policy_file(tmp_path / "policy.pt")
    with pytest.raises(ValueError, match="trained for game 'cartpole', not 'apple'"):
        load_policy(path, game="apple")


def test_env_with_other_spaces_is_refused(tmp_path: Path) -> None:
    path, _, _ = _cartpole_policy_file(tmp_path / "policy.pt")
    policy = load_policy(path)
    with pytest.raises(ValueError, match="expects observations"):
        policy.check_spaces(spaces.Box(0, 1, shape=(8,)), spaces.Discrete(2))
    with pytest.raises(ValueError, match="answers actions"):
        policy.check_spaces(policy.observation_space, spaces.Discrete(9))
    with pytest.raises(ValueError, match="neither one observation"):
        policy.act(np.zeros((2, 5), dtype=np.float32))


def test_file_that_is_not_a_policy_is_refused(tmp_path: Path) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch archive")
    with pytest.raises(ValueError, match="is not a policy file"):
        load_policy(junk)
    with pytest.raises(FileNotFoundError, match="no policy file"):
        load_policy(tmp_path / "missing.pt")


HOSTILE_METADATA: list[tuple[str, Any, str]] = [
    ("not JSON", "{not json", "is not a JSON object"),
    ("a list", "[1, 2]", "is not a JSON object"),
    ("not text", 5, "is not a JSON object"),
    ("game", {"game": 5}, "game must be a game's name"),
    ("missing", {"algorithm": None}, "algorithm must be a name"),
    ("outputs", {"outputs": "bananas"}, "outputs must be one of"),
    ("network", {"network": "mlp"}, "network must be a network spec"),
    ("network spec", {"network": {"kind": "mlp"}}, "network is no network spec"),
    ("huge network", {"network": "huge"}, "not those of the network"),
    ("space", {"observation_space": {"type": "Box"}}, "observation_space is no space"),
    ("demo ids", {"demo_episode_ids": 5}, "demo_episode_ids must be a list of ids"),
    ("hyperparameters", {"hyperparameters": []}, "hyperparameters must be an object"),
    ("alpha", {"alpha": "half"}, "alpha must be a number or null"),
    ("timing", {"timing": "hold"}, "timing must be an object or null"),
]


@pytest.mark.parametrize(
    ("change", "problem"),
    [(change, problem) for _, change, problem in HOSTILE_METADATA],
    ids=[name for name, _, _ in HOSTILE_METADATA],
)
def test_a_file_whose_metadata_is_not_what_this_code_writes_is_refused_naming_the_field(
    tmp_path: Path, change: Any, problem: str
) -> None:
    good, _, envs = _cartpole_policy_file(tmp_path / "good.pt")
    envs.close()
    archive = torch.load(good, weights_only=True)
    metadata = json.loads(archive["metadata"])
    if isinstance(change, dict):
        metadata.update(change)
        if metadata["network"] == "huge":  # a spec that allocates ~40 GB, beside small weights
            metadata["network"] = {**json.loads(archive["metadata"])["network"],
                                   "hidden_sizes": [100_000, 100_000]}  # fmt: skip
        archive["metadata"] = json.dumps(metadata)
    else:
        archive["metadata"] = change
    hostile = tmp_path / "hostile.pt"
    torch.save(archive, hostile)
    # The network is checked against the weights when it is built, on loading.
    built = "network is no" in problem or "not those" in problem
    for read in (load_policy,) if built else (read_policy_metadata, load_policy):
        with pytest.raises(ValueError, match=problem):
            read(hostile)


def test_spaces_round_trip_including_byte_frames() -> None:
    frames = spaces.Box(0, 255, shape=(84, 84, 4), dtype=np.uint8)
    ram = spaces.Box(0, 255, shape=(128,), dtype=np.uint8)
    low, high = np.array([-1, 0], np.float32), np.array([1, 2], np.float32)
    mixed = spaces.Box(low, high, dtype=np.float32)
    for space in (frames, ram, mixed, spaces.Discrete(9), spaces.Discrete(3, start=1)):
        assert space_from_dict(space_to_dict(space)) == space


def test_cnn_policy_round_trip_on_byte_frames(tmp_path: Path) -> None:
    frames = spaces.Box(0, 255, shape=(84, 84, 4), dtype=np.uint8)
    spec = cnn_spec(frames.shape, output_dim=8)
    network = build_network(spec)
    cnn_policy = make_policy(
        network,
        game="gopher",
        env_id="humanlike/Gopher-v0",
        observation_space=frames,
        action_space=spaces.Discrete(8),
        algorithm="dqn",
        outputs="q_values",
        network_spec=spec,
        hyperparameters={},
    )
    policy = load_policy(save_policy(cnn_policy, tmp_path / "cnn.pt"), game="gopher")
    batch = np.random.default_rng(1).integers(0, 256, size=(3, 84, 84, 4), dtype=np.uint8)
    with torch.no_grad():
        expected = network(torch.as_tensor(batch)).argmax(dim=1).numpy()
    np.testing.assert_array_equal(policy.act(batch), expected)


def test_logits_policy_samples_its_softmax_reproducibly() -> None:
    spec = mlp_spec(input_dim=2, output_dim=3, hidden_sizes=())
    network = build_network(spec)
    with torch.no_grad():
        network.layers[1].weight.zero_()
        network.layers[1].bias.copy_(torch.log(torch.tensor([0.7, 0.2, 0.1])))
    policy = make_policy(
        network,
        game="toy",
        env_id="Toy-v0",
        observation_space=spaces.Box(-1, 1, shape=(2,), dtype=np.float32),
        action_space=spaces.Discrete(3),
        algorithm="distill",
        outputs="logits",
        network_spec=spec,
        hyperparameters={},
    )
    observations = np.zeros((20_000, 2), dtype=np.float32)
    policy.seed(5)
    first = policy.act(observations)
    np.testing.assert_allclose(
        np.bincount(first, minlength=3) / len(first), [0.7, 0.2, 0.1], atol=0.02
    )
    policy.seed(5)
    np.testing.assert_array_equal(policy.act(observations), first)


def test_mlp_specs_saved_before_layer_normalisation_build_plain_layers() -> None:
    spec = mlp_spec(input_dim=4, output_dim=2, hidden_sizes=(8,))
    old_spec = {key: value for key, value in spec.items() if key != "layer_norm"}
    plain = build_network(old_spec)
    normalised = build_network(
        mlp_spec(input_dim=4, output_dim=2, hidden_sizes=(8,), layer_norm=True)
    )
    assert not any(isinstance(module, torch.nn.LayerNorm) for module in plain.modules())
    assert any(isinstance(module, torch.nn.LayerNorm) for module in normalised.modules())
    # One scale and one shift per normalised layer, nothing else.
    assert len(normalised.state_dict()) == len(plain.state_dict()) + 2

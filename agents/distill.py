"""The hybrid student of the paper (§3.2.1): policy distillation from an RL teacher and a human.

The student π minimises

    L_mix(π) = α · E_s[−Σ_a softmax(Q_RL(s, ·) / T)_a · log π(a|s)]
             + (1 − α) · E_s[−Σ_a π_HE(a|s) · log π(a|s)]

- the first term is cross-entropy against the teacher's Q-values softened at temperature T
  (soft labels; larger T is softer, T → 0 is the teacher's arg-max),
- the second is cross-entropy against the human's actions as one-hot labels (hard labels),
- the states s of *both* terms are the human demonstration frames, as the paper found best,
- α ∈ [0, 1] trades the teacher against the human; α = 0 is behaviour cloning, which needs no
  teacher (the student's spaces then come from the game's env).

As in the paper: an MLP with dropout 0.5, Adam at lr 1e-4, the demo frames split at random into
train and test sets (paper: 14,500 / 1,500 of 16,000, `test_fraction` = 1,500 / 16,000), and the
checkpoint with the best test accuracy kept. Test accuracy is agreement of the student's arg-max
with the arg-max of the mixed target α · softmax(Q/T) + (1 − α) · onehot(human action), which is
the human's action at α = 0 and the teacher's greedy action at α = 1.

The student acts at the rate its demonstrations were decided at (`agents.control_rate`): a
Gopher student of the play env's 60 Hz frames at frame skip 1, one of demos blocked into agent
steps at 4; its policy file says which (`frame_skip`).

The teacher is frozen: its Q-values are computed once, without gradient, before training. The
frames are the demonstrations' transitions (`agents.demonstrations.Demonstrations`), and the
student's policy file names the episodes it learnt from. `train` follows the trainer contract of
`agents.training`, one unit of work per epoch.

Example::

    result = train(DistillConfig(alpha=0.9), demos, teacher=teacher)
    save_policy(result.policy, "apple-hybrid.pt")
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces

from agents import timing
from agents.configs import DistillConfig, check_alpha_temperature
from agents.control_rate import demos_frame_skip
from agents.demonstrations import Demonstrations
from agents.networks import build_network, mlp_spec, resolve_device, spec_for_observations
from agents.policy import Policy, make_policy
from agents.training import (
    Checkpoint,
    Progress,
    ProgressCallback,
    StopCallback,
    TrainResult,
    config_dict,
    end_of_unit,
    generator_states,
    load_checkpoint,
    restore_generators,
)
from games import GAMES


def mixed_loss(
    student_logits: torch.Tensor,
    human_actions: torch.Tensor,
    teacher_q_values: torch.Tensor,
    alpha: float,
    temperature: float,
) -> torch.Tensor:
    """L_mix on a batch of demo states (see the module docstring); the teacher's Q-values are
    detached, so no gradient ever reaches the teacher."""
    check_alpha_temperature(alpha, temperature)
    log_probs = F.log_softmax(student_logits, dim=1)
    teacher_probs = F.softmax(teacher_q_values.detach() / temperature, dim=1)
    teacher_term = -(teacher_probs * log_probs).sum(dim=1).mean()
    human_term = F.nll_loss(log_probs, human_actions)
    return alpha * teacher_term + (1.0 - alpha) * human_term


def mixed_target_actions(
    human_actions: torch.Tensor, teacher_q_values: torch.Tensor, alpha: float, temperature: float
) -> torch.Tensor:
    """Arg-max of α · softmax(Q/T) + (1 − α) · onehot(human action): the label test accuracy
    is measured against."""
    teacher_probs = F.softmax(teacher_q_values / temperature, dim=1)
    human_probs = F.one_hot(human_actions, teacher_q_values.shape[1]).float()
    return (alpha * teacher_probs + (1.0 - alpha) * human_probs).argmax(dim=1)


def split_demo_frames(
    num_frames: int, test_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """A random split of frame indices into (train, test), `round(num_frames · test_fraction)`
    frames for test."""
    test_size = round(num_frames * test_fraction)
    if test_size < 1 or test_size >= num_frames:
        raise ValueError(
            f"{num_frames} demo frames are too few for a test fraction of {test_fraction}"
        )
    order = np.random.default_rng(seed).permutation(num_frames)
    return order[test_size:], order[:test_size]


def _student_spaces(
    demos: Demonstrations, teacher: Policy | None
) -> tuple[str, str, spaces.Space, spaces.Space]:
    """The game, env id and spaces of the student: the teacher's, or without one the game's env."""
    if teacher is not None:
        return (
            teacher.game,
            teacher.metadata["env_id"],
            teacher.observation_space,
            teacher.action_space,
        )
    spec = GAMES.get(demos.game)
    env_id = spec.env_id if spec is not None else demos.game
    env = gym.make(env_id)
    try:
        return demos.game, env_id, env.observation_space, env.action_space
    finally:
        env.close()


def _observation_scale(observation_space: spaces.Space) -> float:
    """What a timed student multiplies its observations by before the context joins them (the
    MLP's own input scale: 1/255 for bytes)."""
    return 1.0 / 255.0 if observation_space.dtype == np.uint8 else 1.0


def _policy_timing(config: DistillConfig, observation_space: spaces.Space) -> dict[str, Any]:
    """The `timing` entry of a timed student's policy file (`agents.policy`)."""
    return {
        "design": config.timing,
        "observation_scale": _observation_scale(observation_space),
        "max_hold_steps": timing.MAX_HOLD_STEPS,
    }


def _timed_inputs(
    game: str,
    config: DistillConfig,
    observation_space: spaces.Space,
    num_actions: int,
    observations: np.ndarray,
    labels: np.ndarray,
    episode_index: np.ndarray,
) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """A timed student's inputs (each observation, scaled, then the person's context before that
    step), the previous actions, and its network's spec: an MLP over both."""
    shape = observation_space.shape or ()
    if len(shape) != 1:
        raise ValueError(
            f"a timed student ({config.timing!r}) reads vector observations, got shape "
            f"{shape}; train it on the game's vector or RAM observations, or "
            "set timing to 'markov'"
        )
    previous, held, since_target = timing.demo_context(game, observations, labels, episode_index)
    context = timing.hold_features(previous, held, since_target, num_actions)
    scaled = observations.astype(np.float32) * np.float32(_observation_scale(observation_space))
    observation_dim, context_dim = int(shape[0]), timing.context_size(num_actions)
    spec = mlp_spec(
        input_dim=observation_dim + context_dim,
        output_dim=timing.output_size(config.timing, num_actions),
        hidden_sizes=config.hidden_sizes,
        dropout=config.dropout,
    )
    inputs = torch.as_tensor(np.concatenate([scaled, context], axis=1))
    return inputs, torch.as_tensor(previous), spec


def train(
    config: DistillConfig,
    demos: Demonstrations,
    *,
    teacher: Policy | None = None,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
    checkpoint: Checkpoint | None = None,
) -> TrainResult:
    """Train a student on the demos' frames (what was seen before each action, the action taken)
    and the teacher's Q-values on the same frames (see `agents.training` for the contract).

    The result holds the best-test-accuracy student and one curve point per epoch (train/test
    loss, test accuracy, agreement with the human and with the teacher on the test set,
    seconds). At α = 0 (behaviour cloning) the teacher may be None: the student's spaces are
    then those of the demos' game env, and its teacher agreement is NaN."""
    if teacher is None and config.alpha > 0:
        raise ValueError(f"alpha = {config.alpha} needs a teacher; only alpha = 0 trains without")
    game, env_id, observation_space, action_space = _student_spaces(demos, teacher)
    # The student acts at the rate its demos were decided at (`agents.control_rate`).
    frame_skip = demos_frame_skip(demos)
    reader = "the teacher reads" if teacher is not None else f"{env_id} has"
    if not isinstance(action_space, spaces.Discrete):
        raise ValueError(f"distillation needs Discrete actions, {reader} {action_space}")
    frames = demos.transitions()
    observations, actions = frames.observations, frames.actions
    if observations.shape[1:] != observation_space.shape:
        raise ValueError(
            f"demo observations have shape {observations.shape[1:]}, {reader} "
            f"{observation_space.shape}"
        )
    if actions.shape != (len(observations),):
        raise ValueError(
            f"need one action per observation: {len(observations)} observations, "
            f"actions of shape {actions.shape}"
        )
    num_actions = int(action_space.n)
    labels = actions.astype(np.int64) - int(action_space.start)
    if labels.min(initial=0) < 0 or labels.max(initial=0) >= num_actions:
        raise ValueError(f"demo actions must lie in {action_space}")
    train_frames, test_frames = split_demo_frames(
        len(observations), config.test_fraction, config.seed
    )

    device = resolve_device(config.device)
    torch.manual_seed(config.seed)
    generator = torch.Generator(device="cpu").manual_seed(config.seed)
    timed = config.timing in timing.TIMED_DESIGNS
    all_labels = torch.as_tensor(labels, device=device)
    if teacher is not None:
        all_teacher_q = teacher.outputs(observations).to(device)
    else:
        # At α = 0 the teacher's term weighs nothing; uniform labels stand in for it.
        all_teacher_q = torch.zeros(len(observations), num_actions, device=device)
    if timed:
        all_inputs, all_previous, network_spec = _timed_inputs(
            game, config, observation_space, num_actions, observations, labels, frames.episode_index
        )
        all_inputs, all_previous = all_inputs.to(device), all_previous.to(device)
    else:
        all_inputs = torch.as_tensor(observations, device=device)
        all_previous = torch.full((len(observations),), timing.NO_ACTION, device=device)
        network_spec = spec_for_observations(
            observation_space, num_actions, config.hidden_sizes, config.dropout
        )

    def loss_of(outputs: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        human, teacher_q = all_labels[index], all_teacher_q[index]
        if timed:
            return timing.timed_loss(
                outputs,
                all_previous[index],
                human,
                teacher_q,
                config.alpha,
                config.temperature,
                config.timing,
            )
        return mixed_loss(outputs, human, teacher_q, config.alpha, config.temperature)

    train_index = torch.as_tensor(train_frames, device=device)
    test_index = torch.as_tensor(test_frames, device=device)
    test_targets = mixed_target_actions(
        all_labels[test_index], all_teacher_q[test_index], config.alpha, config.temperature
    )
    test_teacher_actions = all_teacher_q[test_index].argmax(dim=1)

    student = build_network(network_spec).to(device)
    optimizer = torch.optim.Adam(student.parameters(), lr=config.learning_rate, fused=True)

    history: list[dict[str, float]] = []

    def selection_of(row: dict[str, float]) -> float:
        """What the kept checkpoint is the best of: a Markov student's test accuracy, a timed
        one's test loss (its arg-max action is mostly "keep going" and says little of its fit)."""
        return -row["test_loss"] if timed else row["test_accuracy"]

    best_selection = -math.inf
    best_state: dict[str, Any] = {}
    first_epoch, seconds_before = 0, 0.0
    saved = load_checkpoint(checkpoint, config)
    if saved is not None:
        student.load_state_dict(saved["student"])
        optimizer.load_state_dict(saved["optimizer"])
        # Dropout on CUDA draws from the device's own generator, restored with the others.
        restore_generators(saved["generators"], generator=generator, device=device)
        best_state, best_selection = saved["best_state"], saved["best_selection"]
        history, first_epoch, seconds_before = saved["history"], saved["epoch"], saved["seconds"]
    started = time.perf_counter()
    stopped = False

    def state() -> dict[str, Any]:
        """Everything the next epoch needs, after epoch `epoch` (read when a save is due)."""
        return {
            "config": config_dict(config),
            "student": student.state_dict(),
            "optimizer": optimizer.state_dict(),
            "generators": generator_states(generator=generator, device=device),
            "best_state": best_state,
            "best_selection": best_selection,
            "history": history,
            "epoch": epoch + 1,
            "seconds": history[-1]["seconds"],
        }

    for epoch in range(first_epoch, config.epochs):
        student.train()
        shuffled = train_index[torch.randperm(len(train_index), generator=generator).to(device)]
        train_losses = []
        for batch in shuffled.split(config.batch_size):
            loss = loss_of(student(all_inputs[batch]), batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            train_losses.append(loss.item())

        student.eval()
        with torch.no_grad():
            test_outputs = student(all_inputs[test_index])
            test_loss = loss_of(test_outputs, test_index).item()
            test_log_probs = (
                timing.action_log_probs(test_outputs, all_previous[test_index], config.timing)
                if timed
                else test_outputs
            )
        predicted = test_log_probs.argmax(dim=1)
        test_accuracy = (predicted == test_targets).float().mean().item()
        teacher_agreement = (
            (predicted == test_teacher_actions).float().mean().item()
            if teacher is not None
            else float("nan")
        )
        row = {
            "epoch": float(epoch + 1),
            "train_loss": float(np.mean(train_losses)),
            "test_loss": test_loss,
            "test_accuracy": test_accuracy,
            "human_agreement": (predicted == all_labels[test_index]).float().mean().item(),
            "teacher_agreement": teacher_agreement,
            "seconds": seconds_before + time.perf_counter() - started,
        }
        history.append(row)
        if selection_of(row) > best_selection:
            best_selection = selection_of(row)
            best_state = copy.deepcopy(student.state_dict())
        if progress is not None:
            progress(
                Progress(
                    done=epoch + 1,
                    total=config.epochs,
                    phase="distill",
                    unit="epochs",
                    point=row,
                )
            )
        stopped = epoch + 1 < config.epochs and end_of_unit(checkpoint, should_stop, state)
        if stopped:
            break

    student.load_state_dict(best_state)
    teacher_metadata = {"teacher": teacher.metadata} if teacher is not None else {}
    policy = make_policy(
        student,
        game=game,
        env_id=env_id,
        observation_space=observation_space,
        action_space=action_space,
        algorithm="distill",
        outputs="logits",
        network_spec=network_spec,
        timing=_policy_timing(config, observation_space) if timed else None,
        hyperparameters=dataclasses.asdict(config) | teacher_metadata,
        alpha=config.alpha,
        temperature=config.temperature,
        demo_episode_ids=demos.episode_ids,
        device=str(device),
        frame_skip=frame_skip,
    )
    return TrainResult(
        policy=policy,
        metrics={
            "epochs": len(history),
            "frames": len(observations),
            "wall_s": history[-1]["seconds"] if history else 0.0,
            "best_test_accuracy": max(history, key=selection_of)["test_accuracy"]
            if history
            else float("nan"),
        },
        curve=history,
        stopped=stopped,
    )

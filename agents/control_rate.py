"""A policy's control rate: how many of its game's frames each of its decisions lasts.

People and bots play every game on its play env, one decision per frame (`GameSpec.fps`: Apple
and the racer 30 frames/s, Gopher 60). Apple's and the racer's agents act once per frame too.
Gopher's agent env (`humanlike/Gopher-v0`) acts once per 4 frames (`gopher.AGENT_FRAME_SKIP`,
15 steps/s), and a Gopher student can learn either from the 60 Hz recordings as they were
decided (frame skip 1) or from them blocked into 4-frame agent steps
(`agents.demonstrations.gopher_agent_steps`). Whatever it learnt at, it must act at: a student
that learnt 60 decisions a second and acts 15 times a second misses the short taps of fire it
learnt, and one that learnt 4-frame blocks and decides every frame re-decides mid-block.

So a policy file says its rate (`agents.policy`, metadata `frame_skip`, written by the trainers
from the rate of what they learnt from: `demos_frame_skip`, or the env they trained on); a file
written before the field keeps the rate its game's policies had then (`default_frame_skip`: 4
for Gopher, 1 for the others). Everything that runs a policy runs it at that rate:

- on a game's env (`agents.evaluate.run_episodes`, `agents.demonstrations.record_policy`, and so
  the `evaluate`, `judge`, `sweep_alpha` kinds and the timing a training job stores), through
  `policy_env`, which makes that env at the policy's frame skip (`rate_env`);
- on the play env through the play session (`record_demos`, the admin's watch page, and the
  study clips cut from those recordings), where the policy decides every `frame_skip` frames
  and holds its action in between (`app.play.actors.PolicyActor`), which is how the agent env
  itself repeats an action over its frames (ALE applies sticky actions per frame either way).

`steps_per_second` and `episode_frame_skip` read the rate a recorded episode was decided at
from its metadata (`fps`, or Gopher's `frame_skip`), which is how the behaviour statistics and
the judge read their seconds.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any, Protocol

from games import GAMES, gopher, spec_for_env

FRAME_SKIPS: dict[str, tuple[int, ...]] = {"gopher": (1, gopher.AGENT_FRAME_SKIP)}
"""The frame skips a game's policies may act at; a game not named here acts every frame."""


class HasMetadata(Protocol):
    """A policy, or anything that carries a policy's metadata."""

    @property
    def metadata(self) -> Mapping[str, Any]: ...


class RecordedEpisode(Protocol):
    """An `agents.demonstrations.Episode`, as far as its rate goes."""

    @property
    def game(self) -> str: ...

    @property
    def source(self) -> str: ...

    @property
    def metadata(self) -> Mapping[str, Any]: ...


def default_frame_skip(game: str) -> int:
    """The frame skip of a policy file that does not say its own: the rate its game's policies
    acted at before files carried it (Gopher's agent env, 4; 1 elsewhere)."""
    return gopher.AGENT_FRAME_SKIP if game == "gopher" else 1


def check_frame_skip(game: str, frame_skip: Any) -> int:
    """`frame_skip` if `game`'s policies can act at it (`FRAME_SKIPS`), else a ValueError naming
    the frame skips there are."""
    allowed = FRAME_SKIPS.get(game, (1,))
    if isinstance(frame_skip, bool) or frame_skip not in allowed:
        raise ValueError(
            f"frame_skip must be one of {list(allowed)} for {game!r}, got {frame_skip!r}"
        )
    return int(frame_skip)


def frame_skip_of(policy_metadata: Mapping[str, Any]) -> int:
    """The frame skip a policy acts at: its metadata's `frame_skip`, or its game's default."""
    value = policy_metadata.get("frame_skip")
    return default_frame_skip(policy_metadata["game"]) if value is None else int(value)


def rate_env(
    env_id: str, frame_skip: int, env_kwargs: Mapping[str, Any] | None = None
) -> tuple[str, dict[str, Any]]:
    """The env id and keyword arguments of `env_id` stepping `frame_skip` frames per step.

    Only Gopher's agent env has a frame skip (its `frame_skip` argument); any other env takes
    frame skip 1 alone. A `max_episode_steps` in `env_kwargs` is a length of play at the rate
    the kwargs were written for (their own `frame_skip`, else the agent env's 4) and is kept as
    long in frames: the 120 s session's 1,800 agent steps are 7,200 steps at frame skip 1."""
    kwargs = dict(env_kwargs or {})
    spec = spec_for_env(env_id)
    game = spec.name if spec is not None else env_id
    if game != "gopher":
        if frame_skip != 1:
            raise ValueError(
                f"{env_id} steps every frame; it cannot act at frame skip {frame_skip}"
            )
        return env_id, kwargs
    frame_skip = check_frame_skip(game, frame_skip)
    written_for = int(kwargs.get("frame_skip", gopher.AGENT_FRAME_SKIP))
    if kwargs.get("max_episode_steps") is not None:
        kwargs["max_episode_steps"] = int(kwargs["max_episode_steps"]) * written_for // frame_skip
    kwargs["frame_skip"] = frame_skip
    return env_id, kwargs


def policy_env(
    policy: HasMetadata, env_id: str, env_kwargs: Mapping[str, Any] | None = None
) -> tuple[str, dict[str, Any]]:
    """The env a policy acts in at its own rate: `rate_env` at its `frame_skip_of`. An env that
    is none of the games (a test's CartPole) is returned as it is."""
    if spec_for_env(env_id) is None:
        return env_id, dict(env_kwargs or {})
    return rate_env(env_id, frame_skip_of(policy.metadata), env_kwargs)


def judged_frame_skip(game: str, policies: Iterable[HasMetadata]) -> int:
    """The one rate several sources are judged at, side by side (the `judge` kind, a sweep's
    judge): the coarsest frame skip among the policies (each acts at its own; recordings at the
    play env's rate are blocked to it, `agents.judge.at_agent_rate`), else the game's default
    (Gopher's agent steps). Policies that learnt from 60 Hz demos are so judged at 60 Hz, like
    the people they learnt from."""
    return max(
        (frame_skip_of(policy.metadata) for policy in policies), default=default_frame_skip(game)
    )


def play_ticks_per_decision(policy: HasMetadata) -> int:
    """How many ticks of the play env (one frame each) a policy's decision lasts there."""
    return frame_skip_of(policy.metadata)


def steps_per_second(episode: RecordedEpisode) -> float:
    """The rate a recorded episode was decided at, in steps per second: its metadata's `fps`;
    for Gopher, else 60 / its `frame_skip`; else its game's frame rate, except a Gopher policy
    rollout that says neither, made on the agent env (15)."""
    if "fps" in episode.metadata:
        return float(episode.metadata["fps"])
    if episode.game == "gopher":
        return float(gopher.FPS) / episode_frame_skip(episode)
    if episode.game in GAMES:
        return float(GAMES[episode.game].fps)
    raise ValueError(f"no control rate known for {episode.game!r}")


def episode_frame_skip(episode: RecordedEpisode) -> int:
    """The frames of its game each step of a recorded episode lasts (`steps_per_second`)."""
    if "fps" in episode.metadata and episode.game in GAMES:
        return max(1, round(GAMES[episode.game].fps / float(episode.metadata["fps"])))
    if episode.game == "gopher":
        if "frame_skip" in episode.metadata:
            return int(episode.metadata["frame_skip"])
        return gopher.AGENT_FRAME_SKIP if episode.source == "policy" else 1
    return 1


def demos_frame_skip(episodes: Iterable[RecordedEpisode]) -> int:
    """The one frame skip every episode of some demonstrations was decided at: the rate a
    student of them learns, and so acts, at. Episodes at several rates are a ValueError (block
    them to one first, `agents.judge.at_agent_rate`)."""
    rates = {episode_frame_skip(episode) for episode in episodes}
    if len(rates) != 1:
        raise ValueError(
            f"demonstrations decided at frame skips {sorted(rates)}; a student learns at one"
            if rates
            else "no demonstrations to read a rate from"
        )
    return rates.pop()


__all__ = [
    "FRAME_SKIPS",
    "check_frame_skip",
    "default_frame_skip",
    "demos_frame_skip",
    "episode_frame_skip",
    "frame_skip_of",
    "judged_frame_skip",
    "play_ticks_per_decision",
    "policy_env",
    "rate_env",
    "steps_per_second",
]

"""Helpers of the console and recordings tests: recorded bot episodes, a policy file, job rows."""

from __future__ import annotations

import asyncio
import tempfile
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, delete, update

from app.artifacts import artifact_store
from app.db import make_session_factory
from app.models import Episode, EpisodeStatus, Policy, Step
from app.play.actors import BotActor
from app.play.recorder import Recorder
from app.play.session import FastClock, PlaySession
from app.settings import Settings
from games import GAMES


def record_bot_episodes(
    engine: Engine, game: str = "apple", bot: str = "humanlike", count: int = 1, seed: int = 0
) -> list[str]:
    """Play `count` episodes of a scripted bot through the play session into the database, as
    `humanlike bot record` does; their ids."""
    factory = make_session_factory(engine)
    recorder = Recorder(factory, server_instance=f"test-{uuid.uuid4().hex}")
    recorder.start()

    async def play_all() -> list[str]:
        ids = []
        for index in range(count):
            spec = GAMES[game]
            actor = BotActor(spec, bot, seed + index)
            session = PlaySession(spec, actor, recorder, seed=seed + index, clock=FastClock())
            session.start()
            await session.done.wait()
            ids.append(session.episode_id)
        return ids

    # In a thread of its own: Playwright's sync API keeps an event loop running in this one.
    with ThreadPoolExecutor(max_workers=1) as pool:
        try:
            return pool.submit(asyncio.run, play_all()).result()
        finally:
            recorder.stop()


def cut_episode(engine: Engine, episode_id: str, steps: int) -> None:
    """Keep only the first `steps` steps of a recorded episode (as if its player had stopped
    there): a short replay for tests that watch it in real time."""
    with make_session_factory(engine)() as session:
        session.execute(delete(Step).where(Step.episode_id == episode_id, Step.index >= steps))
        session.execute(
            update(Episode)
            .where(Episode.id == episode_id)
            .values(steps=steps, status=EpisodeStatus.ABANDONED, flags={"ended_by": "stop"})
        )
        session.commit()


def add_untrained_policy(engine: Engine, settings: Settings, **columns: Any) -> int:
    """An untrained Apple policy file in the artifact store `settings` configure and its
    `policies` row; its id."""
    import torch

    from agents.networks import build_network, spec_for_observations
    from agents.policy import make_policy, save_policy

    env = GAMES["apple"].make_play_env()
    spec = spec_for_observations(env.observation_space, output_dim=9)
    torch.manual_seed(0)
    policy = make_policy(
        build_network(spec),
        game="apple",
        env_id="humanlike/Apple-v0",
        observation_space=env.observation_space,
        action_space=env.action_space,
        algorithm="bc",
        outputs="q_values",
        network_spec=spec,
        hyperparameters={},
    )
    env.close()
    with tempfile.TemporaryDirectory() as scratch:
        written = save_policy(policy, Path(scratch) / "untrained.pt")
        artifact_store(settings, engine).put("policies/untrained.pt", written)
    with make_session_factory(engine)() as session:
        row = Policy(
            name=columns.pop("name", "untrained"),
            game="apple",
            algorithm=columns.pop("algorithm", "bc"),
            path="policies/untrained.pt",
            **columns,
        )
        session.add(row)
        session.commit()
        return row.id

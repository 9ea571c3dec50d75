"""The play socket against a real uvicorn process: SIGKILL mid-episode, reconnect and resume,
abandon after the resume timeout."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from sqlalchemy import text

from app.play.client import PlayClient, create_participant
from tests.conftest import LiveServer, play_for, start_server


def database(server: LiveServer) -> Any:
    return server.engine()


def episode_row(server: LiveServer, episode_id: str) -> Any:
    engine = database(server)
    try:
        with engine.connect() as connection:
            row = connection.execute(
                text("SELECT status, steps, flags, source FROM episodes WHERE id = :id"),
                {"id": episode_id},
            ).one()
            # JSON is text on SQLite and decoded by the driver on PostgreSQL.
            flags = json.loads(row.flags) if isinstance(row.flags, str) else row.flags
            return SimpleNamespace(status=row.status, steps=row.steps, flags=flags)
    finally:
        engine.dispose()


def step_rows(server: LiveServer, episode_id: str) -> list[Any]:
    engine = database(server)
    try:
        with engine.connect() as connection:
            return list(
                connection.execute(
                    text(
                        'SELECT "index", action, input_id, wall_time FROM steps '
                        'WHERE episode_id = :id ORDER BY "index"'
                    ),
                    {"id": episode_id},
                )
            )
    finally:
        engine.dispose()


def events(server: LiveServer, episode_id: str) -> list[tuple[str, int]]:
    engine = database(server)
    try:
        with engine.connect() as connection:
            rows = connection.execute(
                text("SELECT kind, step FROM episode_events WHERE episode_id = :id ORDER BY id"),
                {"id": episode_id},
            )
            return [(row.kind, row.step) for row in rows]
    finally:
        engine.dispose()


def test_sigkill_mid_episode_keeps_every_step_older_than_a_second(
    tmp_path: Path, db_url: str
) -> None:
    server = start_server(tmp_path / "data", database_url=db_url)
    token = create_participant(server.base_url)

    async def scenario() -> tuple[str, int]:
        client = await PlayClient.connect(server.base_url, "apple", token)
        episode = await client.start(seed=11)
        await play_for(client, 3.0)
        killed_at = time.monotonic()
        os.kill(server.process.pid, signal.SIGKILL)
        server.process.wait()
        await client.wait_closed()
        # Frames carry the step count after the step: all steps below it were taken.
        old_enough = [f.step for f in client.frames if f.received_at <= killed_at - 1.0]
        return episode["episode"], max(old_enough)

    try:
        episode_id, steps_older_than_a_second = asyncio.run(scenario())
        rows = step_rows(server, episode_id)
        assert steps_older_than_a_second > 30
        assert [row.index for row in rows] == list(range(len(rows)))
        assert len(rows) >= steps_older_than_a_second
        assert episode_row(server, episode_id).status == "running"
    finally:
        server.stop()

    restarted = start_server(server.data_dir, database_url=db_url)
    try:
        row = episode_row(restarted, episode_id)
        assert row.status == "interrupted"
        assert row.steps == len(rows)
        assert row.flags["ended_by"] == "server_died"
    finally:
        restarted.stop()


def test_a_dropped_socket_resumes_the_same_episode_at_the_same_step(
    tmp_path: Path, db_url: str
) -> None:
    server = start_server(
        tmp_path / "data", env={"HUMANLIKE_PLAY_RESUME_TIMEOUT_S": "30"}, database_url=db_url
    )
    token = create_participant(server.base_url)

    async def scenario() -> tuple[str, int, dict[str, Any], int, int]:
        first = await PlayClient.connect(server.base_url, "apple", token)
        episode = await first.start(seed=5)
        await play_for(first, 1.0)
        await first.abort()
        await asyncio.sleep(0.5)
        last_step_seen = first.frames[-1].step
        second = await PlayClient.connect(server.base_url, "apple", token)
        resumed = await second.resume(episode["episode"])
        await asyncio.sleep(0.3)
        first_step_after = second.frames[0].step
        await second.send_input(["ArrowUp"], input_id=10_000)
        await asyncio.sleep(0.5)
        await second.send({"type": "stop"})
        end = await second.next_message("end")
        await second.close()
        return episode["episode"], last_step_seen, resumed, first_step_after, end["steps"]

    try:
        episode_id, last_step_seen, resumed, first_step_after, steps = asyncio.run(scenario())
        assert resumed["type"] == "episode" and resumed["episode"] == episode_id
        time.sleep(0.6)
        rows = step_rows(server, episode_id)
        assert [row.index for row in rows] == list(range(steps))
        recorded = events(server, episode_id)
        assert [kind for kind, _ in recorded][:4] == ["disconnect", "pause", "reconnect", "resume"]
        # Paused while nobody watched: it resumes at the step where it paused.
        paused_at = recorded[1][1]
        assert resumed["step"] == first_step_after == paused_at >= last_step_seen
        assert recorded[3] == ("resume", paused_at)
        row = episode_row(server, episode_id)
        assert (row.status, row.steps) == ("abandoned", steps)
        assert row.flags["ended_by"] == "stop"
    finally:
        server.stop()


def test_without_a_resume_in_time_the_episode_is_abandoned_and_kept(
    tmp_path: Path, db_url: str
) -> None:
    server = start_server(
        tmp_path / "data", env={"HUMANLIKE_PLAY_RESUME_TIMEOUT_S": "1"}, database_url=db_url
    )
    token = create_participant(server.base_url)
    stranger = create_participant(server.base_url)

    async def scenario() -> tuple[str, dict[str, Any], dict[str, Any]]:
        client = await PlayClient.connect(server.base_url, "apple", token)
        episode = await client.start(seed=6)
        await play_for(client, 0.6)
        await client.abort()
        other = await PlayClient.connect(server.base_url, "apple", stranger)
        refused_to_stranger = await other.resume(episode["episode"])
        await other.close()
        await asyncio.sleep(2.0)
        late = await PlayClient.connect(server.base_url, "apple", token)
        refused_late = await late.resume(episode["episode"])
        await late.close()
        return episode["episode"], refused_to_stranger, refused_late

    try:
        episode_id, refused_to_stranger, refused_late = asyncio.run(scenario())
        assert refused_to_stranger["code"] == "unknown_episode"
        assert refused_late["code"] == "unknown_episode"
        time.sleep(0.6)
        row = episode_row(server, episode_id)
        assert row.status == "abandoned"
        assert row.flags["ended_by"] == "disconnect"
        assert row.steps == len(step_rows(server, episode_id)) > 0
    finally:
        server.stop()


def test_a_client_that_never_acks_gets_two_frames_while_its_game_goes_on(
    tmp_path: Path, db_url: str
) -> None:
    server = start_server(tmp_path / "data", database_url=db_url)
    token = create_participant(server.base_url)

    async def scenario() -> tuple[str, int, int, int]:
        client = await PlayClient.connect(server.base_url, "apple", token, auto_ack=False)
        episode = await client.start(seed=8)
        await asyncio.sleep(1.5)
        unacked = len(client.frames)
        await client.send({"type": "ack", "seq": client.frames[-1].seq})
        await asyncio.sleep(0.5)
        after_ack = len(client.frames)
        await client.send({"type": "stop"})
        end = await client.next_message("end")
        await client.close()
        return episode["episode"], unacked, after_ack, end["steps"]

    try:
        episode_id, unacked, after_ack, steps = asyncio.run(scenario())
        assert unacked == 2
        assert after_ack == 4  # one ack frees both slots; the newest frames fill them
        time.sleep(0.6)
        assert len(step_rows(server, episode_id)) == steps > after_ack
    finally:
        server.stop()

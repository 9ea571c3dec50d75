"""Rebuilding, in a new web process, the episode of a dead one (`PlayHub.rebuild` and
`PlaySession.replay`): the replay stands exactly where the stored steps lead (step, score, the
game's state and RNG, frame seqs, input ids, not paused), the rebuilt game stays its
participant's, is held by this process and forgotten when it ends, the `reconnect` event names
the process and status it came from, and the refusals (`unknown_episode`, `not_replayable`)
carry the codes and messages of docs/protocol.md. Histories here are recorded by playing the
game's bot on a fresh env (an in-memory store hands them out); the last test goes through the
database, on SQLite and PostgreSQL. The multi-process scenarios:
tests/app/play/test_scaling_rebuild.py.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from sqlalchemy import Engine, select

from app.db import make_session_factory
from app.models import EpisodeEvent
from app.play import protocol
from app.play.actors import BotActor, HumanActor
from app.play.episode import EpisodeHistory, SessionState
from app.play.frames import FrameStream
from app.play.hub import Player, PlayHub
from app.play.session import PlaySession
from games import GAMES, GameSpec
from tests.app.play.test_play_hub import input_message, until
from tests.app.play.test_play_streaming import MemorySink
from tests.app.play.test_scaling_rebuild import (
    APPLE,
    FrameSocket,
    add_participant,
    play_then_die,
    rebuilt_hub,
    status_and_steps,
)

OWNER = 7
STRANGER = 8
STORED = 120
LAST_INPUT_ID = 41
FIRST_SEQ = 500
EPISODE = "0f6b2a9e-3c1d-4e7a-9b55-2d8c4f1a7e60"
LONG_ID = "e" * 64 + "-beyond-the-64-characters-a-message-quotes"


def recorded(
    steps: int = STORED,
    *,
    spec: GameSpec = APPLE,
    episode_id: str = EPISODE,
    seed: int = 5,
) -> tuple[EpisodeHistory, gym.Env, list[dict[str, Any]]]:
    """A history of `steps` steps of the game's bot (as a dead process stored it), the env that
    played them (to go on as if never interrupted) and each step's info."""
    env = spec.make_play_env()
    bot = BotActor(spec, "optimal" if "optimal" in spec.bots else sorted(spec.bots)[0], seed=0)
    observation, info = env.reset(seed=seed)
    bot.reset(observation, info)
    actions: list[Any] = []
    rewards: list[float] = []
    infos: list[dict[str, Any]] = []
    before: Any = None
    for _ in range(steps):
        action = bot.decide(observation, info).action
        before = np.asarray(observation).copy()
        observation, reward, _, _, info = env.step(action)
        actions.append(int(action))
        rewards.append(float(reward))
        infos.append(dict(info))
    history = EpisodeHistory(
        episode_id=episode_id,
        game=spec.name,
        seed=seed,
        participant_id=OWNER,
        actions=actions,
        rewards=rewards,
        last_observation=before,
        last_input_id=LAST_INPUT_ID,
        first_seq=FIRST_SEQ,
        previous_instance="dead-process",
        previous_status="interrupted",
    )
    return history, env, infos


def replayed(history: EpisodeHistory, spec: GameSpec = APPLE) -> PlaySession:
    session = PlaySession(spec, HumanActor(spec), MemorySink(), seed=history.seed)
    session.replay(history)
    return session


class Shelf:
    """A history store holding given histories: `load` refuses other participants' episodes
    as `EpisodeStore` does, `claim` wins unless `claim_wins` is False; both calls are kept."""

    def __init__(self, *histories: EpisodeHistory, claim_wins: bool = True) -> None:
        self.histories = {history.episode_id: history for history in histories}
        self.claim_wins = claim_wins
        self.loads: list[str] = []
        self.claims: list[str] = []

    def load(self, episode_id: str, participant_id: int, spec: GameSpec) -> EpisodeHistory:
        self.loads.append(episode_id)
        history = self.histories.get(episode_id)
        if history is None or history.participant_id != participant_id:
            raise protocol.ProtocolError("unknown_episode", "not yours")
        return history

    def claim(self, history: EpisodeHistory) -> bool:
        self.claims.append(history.episode_id)
        return self.claim_wins


class Client:
    """One socket of one player on the hub, served until `leave`."""

    def __init__(self, hub: PlayHub, participant_id: int | None) -> None:
        self.socket = FrameSocket()
        self.served = asyncio.create_task(
            hub.serve(self.socket, APPLE, Player(participant_id, participant_id is not None))
        )

    async def resume(self, episode_id: str) -> None:
        self.socket.send({"type": "resume", "episode": episode_id})
        await until(
            lambda: bool(self.socket.headers or self.socket.error_codes()), "resume's answer"
        )

    def errors(self) -> list[tuple[str, str]]:
        return [(error["code"], error["message"]) for error in self.socket.of_type("error")]

    async def leave(self) -> None:
        self.socket.drop()
        await self.served


# -- the replay -----------------------------------------------------------------------------


def test_a_replay_stands_at_the_first_unstored_step_with_the_stored_score_seq_and_input_id() -> (
    None
):
    history, _, _ = recorded()
    assert sum(reward > 0 for reward in history.rewards) >= 2  # apples were collected
    session = replayed(history)
    assert session.step_index == STORED
    assert session.seq == FIRST_SEQ
    assert session.score == APPLE.score(history.rewards, [{}] * STORED)
    assert session.time_left == pytest.approx((900 - STORED) / APPLE.fps)
    assert session.actor.input_id == LAST_INPUT_ID
    assert (session.actor.keys, session.actor.axes, session.actor.seen_seq) == (
        frozenset(),
        None,
        0,
    )
    assert session.state == SessionState.PAUSED and not session.pause_reasons
    assert (session.height, session.width) == session.env.render().shape[:2]
    session.env.close()


def test_a_replayed_game_goes_on_frame_for_frame_like_the_one_never_interrupted() -> None:
    history, original, _ = recorded()
    session = replayed(history)
    np.testing.assert_array_equal(session.env.render(), original.render())
    for index in range(60):
        action = [0, 5, 1, 7, 3][index // 12]
        mine = session.env.step(action)
        theirs = original.step(action)
        np.testing.assert_array_equal(mine[0], theirs[0])
        assert mine[1:4] == theirs[1:4] and mine[4] == theirs[4]
        np.testing.assert_array_equal(session.env.render(), original.render())
    session.env.close()
    original.close()


def test_a_history_without_a_stored_observation_replays_on_its_actions_and_rewards() -> None:
    history, _, _ = recorded()
    session = replayed(dataclasses.replace(history, last_observation=None))
    assert session.step_index == STORED
    session.env.close()


def test_a_replay_whose_last_observation_differs_from_the_stored_one_is_refused() -> None:
    history, _, _ = recorded()
    wrong = np.asarray(history.last_observation).copy()
    wrong[0] += 1
    with pytest.raises(ValueError) as refused:
        replayed(dataclasses.replace(history, last_observation=wrong))
    assert str(refused.value) == f"step {STORED - 1}: the replayed observation differs"


@pytest.mark.parametrize("extra", ["action", "reward"])
def test_a_history_whose_actions_and_rewards_differ_in_number_is_refused(extra: str) -> None:
    history, _, _ = recorded()
    if extra == "action":
        history = dataclasses.replace(history, actions=[*history.actions, 0])
    else:
        history = dataclasses.replace(history, rewards=[*history.rewards, 0.0])
    with pytest.raises(ValueError):
        replayed(dataclasses.replace(history, last_observation=None))


def test_stored_steps_that_go_on_after_the_game_ended_are_refused() -> None:
    history, _, _ = recorded(900)  # Apple is truncated at its 900th step
    longer = dataclasses.replace(
        history, actions=[*history.actions, 0], rewards=[*history.rewards, 0.0]
    )
    with pytest.raises(ValueError) as refused:
        replayed(dataclasses.replace(longer, last_observation=None))
    assert str(refused.value) == "step 899: the replay ended before the stored steps"


def _count_collected(rewards: Sequence[float], infos: Sequence[Mapping[str, Any]]) -> float:
    return float(sum(1 for info in infos if info["collected"]))


def test_a_game_scored_from_its_step_infos_scores_the_replayed_steps_infos() -> None:
    """Like Racer's, whose score reads each step's `incident`: the replay keeps the infos."""
    spec = dataclasses.replace(APPLE, info_keys=("collected",), score=_count_collected)
    history, _, infos = recorded(spec=spec)
    collected = sum(1 for info in infos if info["collected"])
    assert collected >= 2
    session = replayed(history, spec)
    assert session.score == collected
    session.env.close()


# -- the hub ----------------------------------------------------------------------------------


def test_a_rebuilt_game_announces_where_its_steps_end_and_records_where_it_came_from() -> None:
    history, _, _ = recorded()

    async def scenario() -> tuple[MemorySink, FrameSocket, PlaySession]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, history_store=Shelf(history))
        client = Client(hub, OWNER)
        await client.resume(history.episode_id)
        session = hub.sessions[history.episode_id]
        await client.leave()
        await hub.shutdown()
        return sink, client.socket, session

    sink, socket, session = asyncio.run(scenario())
    assert socket.error_codes() == []
    [episode] = socket.of_type("episode")
    assert (episode["episode"], episode["step"]) == (history.episode_id, STORED)
    assert (episode["width"], episode["height"]) == (session.width, session.height)
    seq, step, input_id, flags = socket.headers[0]
    assert (seq, step, input_id, flags) == (
        FIRST_SEQ + 1,
        STORED,
        LAST_INPUT_ID,
        protocol.FLAG_RESUMED,
    )
    reconnects = [event for event in sink.events if event[0] == "reconnect"]
    assert reconnects == [
        (
            "reconnect",
            STORED,
            {"rebuilt": True, "from_instance": "dead-process", "from_status": "interrupted"},
        )
    ]
    assert sink.starts == []  # the same recorded episode goes on


def test_a_rebuilt_game_stays_its_participants_a_stranger_cannot_resume_it_its_owner_can() -> None:
    history, _, _ = recorded()
    store = Shelf(history)

    async def scenario() -> tuple[Client, Client, Client, PlaySession]:
        hub = PlayHub(MemorySink(), GAMES, history_store=store)
        first = Client(hub, OWNER)
        await first.resume(history.episode_id)
        session = hub.sessions[history.episode_id]
        await first.leave()  # the socket drops again: the game waits in this process
        stranger = Client(hub, STRANGER)
        await stranger.resume(history.episode_id)
        again = Client(hub, OWNER)
        await again.resume(history.episode_id)
        assert hub.sessions[history.episode_id] is session
        await stranger.leave()
        await again.leave()
        await hub.shutdown()
        return first, stranger, again, session

    first, stranger, again, session = asyncio.run(scenario())
    assert session.participant_id == OWNER
    assert stranger.errors() == [
        (
            "unknown_episode",
            f"no episode {history.episode_id!r} of yours is waiting to be resumed",
        )
    ]
    assert again.errors() == []
    [episode] = again.socket.of_type("episode")
    assert episode["episode"] == history.episode_id
    assert again.socket.headers[0][3] & protocol.FLAG_RESUMED
    assert store.loads == [history.episode_id]  # found in this process, not rebuilt again
    assert store.claims == [history.episode_id]


def test_a_rebuilt_game_takes_input_above_the_last_stored_id_and_steps_on_from_there() -> None:
    history, _, _ = recorded()

    async def scenario() -> tuple[MemorySink, Client, PlaySession]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, history_store=Shelf(history))
        client = Client(hub, OWNER)
        await client.resume(history.episode_id)
        session = hub.sessions[history.episode_id]
        await until(lambda: bool(sink.steps), "a step of the rebuilt game")
        client.socket.send(input_message(LAST_INPUT_ID, ["ArrowUp"]))
        await until(lambda: bool(client.socket.error_codes()), "the stale input")
        client.socket.send(input_message(LAST_INPUT_ID + 1, ["ArrowUp"]))
        await until(lambda: sink.steps[-1].input_id == LAST_INPUT_ID + 1, "the new input")
        await client.leave()
        await hub.shutdown()
        return sink, client, session

    sink, client, session = asyncio.run(scenario())
    assert client.socket.error_codes() == ["stale_input"]
    first = sink.steps[0]
    assert first.index == STORED
    assert (first.input_id, first.seen_seq, first.info["keys"]) == (LAST_INPUT_ID, 0, [])
    assert [step.index for step in sink.steps] == list(range(STORED, STORED + len(sink.steps)))
    assert sink.steps[-1].info["keys"] == ["ArrowUp"]


def test_a_rebuilt_game_that_ends_is_forgotten_by_the_hub() -> None:
    history, _, _ = recorded()

    async def scenario() -> tuple[MemorySink, Client, dict[str, PlaySession], int]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, history_store=Shelf(history))
        client = Client(hub, OWNER)
        await client.resume(history.episode_id)
        client.socket.send({"type": "stop"})
        await until(lambda: bool(client.socket.of_type("end")), "the end")
        await client.leave()
        sessions, running = dict(hub.sessions), hub.running_games
        await hub.shutdown()
        return sink, client, sessions, running

    sink, client, sessions, running = asyncio.run(scenario())
    [end] = client.socket.of_type("end")
    assert end["episode"] == history.episode_id and end["steps"] >= STORED
    assert [(e.episode_id, e.status, e.flags) for e in sink.ends] == [
        (history.episode_id, "abandoned", {"ended_by": "stop"})
    ]
    assert sessions == {} and running == 0


def test_a_resume_without_a_participant_is_refused_before_anything_is_loaded() -> None:
    history, _, _ = recorded()
    store = Shelf(history)

    async def scenario() -> Client:
        hub = PlayHub(MemorySink(), GAMES, history_store=store)
        client = Client(hub, None)
        await client.resume(EPISODE)
        await client.leave()
        return client

    client = asyncio.run(scenario())
    assert client.errors() == [
        ("unknown_episode", f"no episode {EPISODE!r} of yours is waiting to be resumed")
    ]
    assert store.loads == []


def test_a_rebuild_the_replay_contradicts_is_not_replayable_and_claims_nothing() -> None:
    history, _, _ = recorded()
    wrong = np.asarray(history.last_observation).copy()
    wrong[-1] += 3
    store = Shelf(dataclasses.replace(history, last_observation=wrong))

    async def scenario() -> tuple[Client, dict[str, PlaySession]]:
        hub = PlayHub(MemorySink(), GAMES, history_store=store)
        client = Client(hub, OWNER)
        await client.resume(EPISODE)
        await client.leave()
        return client, dict(hub.sessions)

    client, sessions = asyncio.run(scenario())
    assert client.errors() == [
        (
            "not_replayable",
            f"episode {EPISODE!r} cannot be rebuilt: "
            f"step {STORED - 1}: the replayed observation differs",
        )
    ]
    assert store.claims == [] and sessions == {}
    assert client.socket.headers == []


def test_a_rebuild_another_process_claimed_meanwhile_is_refused_as_resumed_elsewhere() -> None:
    history, _, _ = recorded()
    store = Shelf(history, claim_wins=False)

    async def scenario() -> tuple[Client, MemorySink, dict[str, PlaySession]]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, history_store=store)
        client = Client(hub, OWNER)
        await client.resume(EPISODE)
        await client.leave()
        return client, sink, dict(hub.sessions)

    client, sink, sessions = asyncio.run(scenario())
    assert client.errors() == [
        ("unknown_episode", f"episode {EPISODE!r} was resumed elsewhere meanwhile")
    ]
    assert store.claims == [EPISODE] and sessions == {}
    assert sink.events == [] and sink.steps == [] and client.socket.headers == []


def test_the_hubs_refusals_quote_at_most_64_characters_of_the_episode_id_it_was_given() -> None:
    """The protocol caps a `resume`'s id at 64 characters; the hub quotes no more whatever its
    caller passes (the id of the stored episode is the key `load` answers with)."""
    history, _, _ = recorded(episode_id=LONG_ID)
    wrong = np.asarray(history.last_observation).copy()
    wrong[0] += 1

    async def refusal(store: Shelf, participant_id: int | None) -> protocol.ProtocolError:
        hub = PlayHub(MemorySink(), GAMES, history_store=store)
        stream = FrameStream(FrameSocket())
        with pytest.raises(protocol.ProtocolError) as refused:
            await hub.resume(LONG_ID, Player(participant_id, True), stream, APPLE)
        await stream.close()
        assert hub.sessions == {}
        return refused.value

    async def scenario() -> list[tuple[str, str]]:
        refusals = [
            await refusal(Shelf(history), None),
            await refusal(Shelf(dataclasses.replace(history, last_observation=wrong)), OWNER),
            await refusal(Shelf(history, claim_wins=False), OWNER),
        ]
        return [(error.code, error.message) for error in refusals]

    quoted = repr(LONG_ID[:64])
    assert asyncio.run(scenario()) == [
        ("unknown_episode", f"no episode {quoted} of yours is waiting to be resumed"),
        (
            "not_replayable",
            f"episode {quoted} cannot be rebuilt: step {STORED - 1}: "
            "the replayed observation differs",
        ),
        ("unknown_episode", f"episode {quoted} was resumed elsewhere meanwhile"),
    ]


# -- through the database ---------------------------------------------------------------------


def test_a_rebuild_on_the_database_stores_its_reconnect_event_and_ends_as_its_own(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    participant_id = add_participant(migrated_engine)

    async def scenario() -> tuple[str, int, dict[str, PlaySession]]:
        episode_id, _ = await play_then_die(factory, participant_id, 0.4)
        stored = status_and_steps(migrated_engine, episode_id)[1]
        hub, recorder = rebuilt_hub(factory, "new-process")
        client = Client(hub, participant_id)
        await client.resume(episode_id)
        assert client.socket.error_codes() == []
        assert hub.sessions[episode_id].participant_id == participant_id
        client.socket.send({"type": "stop"})
        await until(lambda: bool(client.socket.of_type("end")), "the end")
        await client.leave()
        await asyncio.to_thread(recorder.stop)
        return episode_id, stored, dict(hub.sessions)

    episode_id, stored, sessions = asyncio.run(scenario())
    assert sessions == {}
    with factory() as session:
        events = session.execute(
            select(EpisodeEvent.step, EpisodeEvent.detail).where(
                EpisodeEvent.episode_id == episode_id, EpisodeEvent.kind == "reconnect"
            )
        ).all()
    assert [(step, detail) for step, detail in events] == [
        (stored, {"rebuilt": True, "from_instance": "dead-process", "from_status": "running"})
    ]
    status, steps, indices = status_and_steps(migrated_engine, episode_id)
    assert status == "abandoned" and indices == list(range(steps))

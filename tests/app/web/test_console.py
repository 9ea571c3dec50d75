"""The admin console and the recordings pages: who may see them, what they show, the demo
counts, the job feed, and replays and policies watched through the staff socket."""

from __future__ import annotations

import asyncio
import re
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import Field
from sqlalchemy import Engine, func, select, update

from agents.pipelines.data_sizes import STUDENT_DEMO_FRAMES, shortfall_warning
from app.db import make_session_factory
from app.jobs.kinds import JobKind, JobParams, NoopParams, run_noop
from app.models import Episode, EpisodeSource, Job, JobStatus, Policy, Step
from app.play import protocol
from app.play.actors import BotActor, ReplayActor
from app.play.episode import EpisodeEnd, EpisodeStart, StepRecord
from app.play.session import FastClock, PlaySession
from app.web import timing
from app.web.job_forms import form_for
from app.web.routes import console
from app.web.routes.recordings import load_replay
from games import GAMES
from tests.conftest import Account
from tests.console_support import add_untrained_policy, cut_episode, record_bot_episodes

ADMIN_PAGES = [
    "/console/jobs",
    "/console/jobs.json",
    "/console/launch/sleep",
    "/console/policies/1",
    "/console/demos/count?game=apple",
]


def staff_client(client: TestClient, account: Account, login: Any) -> TestClient:
    other = TestClient(client.app)
    login(other, account)
    return other


# -- access -------------------------------------------------------------------------------------


def test_console_pages_refuse_experimenters_and_send_strangers_to_log_in(
    client: TestClient, experimenter_user: Account, login: Any
) -> None:
    for path in ADMIN_PAGES:
        page = client.get(path, headers={"accept": "text/html"}, follow_redirects=False)
        if path.endswith(".json") or "/count" in path:
            assert client.get(path).status_code == 401, path
        else:
            assert page.status_code == 303, path
            assert page.headers["location"].startswith("/login?next="), path
    experimenter = staff_client(client, experimenter_user, login)
    for path in ADMIN_PAGES:
        refused = experimenter.get(path)
        assert refused.status_code == 403, path
        assert refused.json()["error"]["code"] == "forbidden"
    assert experimenter.get("/recordings").status_code == 200
    anonymous = client.get("/recordings", headers={"accept": "text/html"}, follow_redirects=False)
    assert anonymous.status_code == 303


def test_staff_landing_pages_and_navigation_link_the_new_pages(
    client: TestClient, admin_user: Account, experimenter_user: Account, login: Any
) -> None:
    admin = staff_client(client, admin_user, login)
    home = admin.get("/admin").text
    for link in ('href="/console/jobs"', 'href="/console/policies"', 'href="/recordings"'):
        assert link in home
    experimenter = staff_client(client, experimenter_user, login)
    page = experimenter.get("/experimenter").text
    assert 'href="/recordings"' in page and "Nothing has been recorded yet" in page
    assert 'href="/console/jobs"' not in page and 'href="/console/policies"' in page


# -- recordings and counts ----------------------------------------------------------------------


def test_recordings_list_filters_and_counts_what_was_recorded(
    client: TestClient,
    migrated_engine: Engine,
    experimenter_user: Account,
    admin_user: Account,
    login: Any,
) -> None:
    ids = record_bot_episodes(migrated_engine, count=2)
    experimenter = staff_client(client, experimenter_user, login)
    page = experimenter.get("/recordings").text
    assert "<strong>2</strong> episodes, <strong>1800</strong> frames" in page
    for episode_id in ids:
        assert f'href="/recordings/{episode_id}"' in page
    assert "bot humanlike" in page and "choose one game to export" in page
    assert "<strong>0</strong> episodes" in experimenter.get("/recordings?source=human").text
    chosen = experimenter.get("/recordings?game=apple&source=bot").text
    assert "/api/demos/export?game=apple&amp;source=bot&amp;status=running" in chosen
    assert "status=completed" in chosen and "format=npz" in chosen and "format=minari" in chosen
    assert experimenter.get("/recordings?source=alien").status_code == 400
    # The filter form sends its empty boxes as empty values: they filter nothing.
    blank = experimenter.get("/recordings?game=apple&participant=&since=&until=")
    assert blank.status_code == 200 and "<strong>2</strong> episodes" in blank.text
    for query, name in (("participant=x", "participant"), ("since=yesterday", "since")):
        refused = experimenter.get(f"/recordings?{query}")
        assert refused.status_code == 400 and name in refused.text, refused.text
    home = experimenter.get("/experimenter").text
    assert "<td>2</td><td>1800</td>" in home

    admin = staff_client(client, admin_user, login)
    counted = admin.get("/console/demos/count", params={"game": "apple", "source": "bot"})
    needed = STUDENT_DEMO_FRAMES["apple"].frames
    assert counted.json() == {
        "game": "apple",
        "episodes": 2,
        "frames": 1800,
        "frames_needed": needed,
        "warning": shortfall_warning("apple", 1800),
    }
    assert f"1,800 frames is fewer than a student needs ({needed:,})" in counted.json()["warning"]
    unmeasured = admin.get("/console/demos/count", params={"game": "racer"}).json()
    assert unmeasured["frames_needed"] is None and unmeasured["warning"] is None
    none = admin.get("/console/demos/count", params={"game": "apple", "source": "human"})
    assert none.json()["episodes"] == 0
    assert admin.get("/console/demos/count", params={"game": "pong"}).status_code == 400


def test_a_recorded_episode_page_offers_its_replay(
    client: TestClient, migrated_engine: Engine, experimenter_user: Account, login: Any
) -> None:
    (episode_id,) = record_bot_episodes(migrated_engine)
    experimenter = staff_client(client, experimenter_user, login)
    page = experimenter.get(f"/recordings/{episode_id}").text
    assert '"mode": "replay"' in page and episode_id in page and 'id="watch-start"' in page
    assert experimenter.get("/recordings/nope").status_code == 404


STORED_TIMING = {
    "episodes": 5,
    "seed": 20_000,
    "statistics": {
        "hold_s": {
            "unit": "s",
            "description": "length of each run of one action",
            "edges": [0.0, 0.5, 1.0],
            "policy": {"counts": [8, 2], "median": 0.1, "values": 10, "episodes": 5},
            "demonstrators": {"counts": [1, 3], "median": 0.7, "values": 4, "episodes": 2},
        }
    },
}


def test_the_recordings_of_one_policy_show_its_timing_beside_its_demonstrators(
    client: TestClient, migrated_engine: Engine, experimenter_user: Account, login: Any
) -> None:
    ids = record_bot_episodes(migrated_engine, count=2)
    with make_session_factory(migrated_engine)() as session:
        rows = [
            Policy(name=name, game="apple", algorithm=algorithm, path="policies/none.pt",
                   params={"demo_episode_ids": demos}, metrics=metrics)
            for name, algorithm, demos, metrics in (
                ("student", "distill", ids, {"timing_histograms": STORED_TIMING}),
                ("teacher", "dqn", [], {}),
                ("older", "distill", ids, {}),
            )
        ]  # fmt: skip
        session.add_all(rows)
        session.flush()
        student, teacher, older = (row.id for row in rows)
        played = update(Episode).where(Episode.id == ids[0])
        session.execute(played.values(source=EpisodeSource.POLICY, policy_id=student))
        session.commit()
    experimenter = staff_client(client, experimenter_user, login)
    listing = experimenter.get("/recordings").text
    assert f'href="/recordings?policy={student}"' in listing and 'id="timing"' not in listing
    page = experimenter.get(f"/recordings?policy={student}").text
    assert "<strong>1</strong> episodes" in page and "and no policy, to export" in page
    assert f'<input type="hidden" name="policy" value="{student}">' in page
    # Per bin a policy bar beside a demonstrators' bar, each its side's share of values, on one
    # scale: the policy's 8 of 10 in the first bin is the tallest.
    bars = re.findall(
        r'class="timing-bar (\w+)" data-bin="(\d)" data-count="(\d+)".*? height="([\d.]+)"', page
    )
    shares = [("policy", 0.8), ("demonstrators", 0.25), ("policy", 0.2), ("demonstrators", 0.75)]
    assert [(side, count) for side, _, count, _ in bars] == [
        ("policy", "8"), ("demonstrators", "1"), ("policy", "2"), ("demonstrators", "3")
    ]  # fmt: skip
    for (side, _, _, height), (expected_side, share) in zip(bars, shares, strict=True):
        assert side == expected_side and float(height) == pytest.approx(
            timing.PLOT_H * share / 0.8, abs=0.01
        )
    assert 'data-side="policy">0.1</span> s' in page and "10 values over 5 episodes" in page
    assert 'data-side="demonstrators">0.7</span> s' in page and "≥ 0.5 s" in page
    for other, why in (
        (teacher, "learnt from no human demonstrations"),
        (older, "has no stored timing"),
        (999_999, "There is no such policy"),
    ):
        assert why in experimenter.get(f"/recordings?policy={other}").text


# -- replays ------------------------------------------------------------------------------------


class CaptureSink:
    """Keeps what a session records, in memory."""

    def __init__(self) -> None:
        self.observations: list[np.ndarray] = []
        self.actions: list[Any] = []
        self.final: np.ndarray | None = None
        self.status: str | None = None

    def start_episode(self, start: EpisodeStart) -> None:
        self.reset_observation = np.array(start.observation)

    def append_step(self, episode_id: str, step: StepRecord) -> None:
        self.observations.append(np.array(step.observation))
        self.actions.append(step.action)

    def add_event(self, episode_id: str, kind: str, step: int, detail: dict[str, Any]) -> None:
        pass

    def finish_episode(self, end: EpisodeEnd) -> None:
        self.final = np.array(end.final_observation)
        self.status = end.status.value


def play(actor: Any, seed: int, game: str = "apple") -> CaptureSink:
    sink = CaptureSink()

    async def run() -> None:
        session = PlaySession(GAMES[game], actor, sink, seed=seed, clock=FastClock())
        session.start()
        await session.done.wait()

    asyncio.run(run())
    return sink


def test_the_replay_actor_reproduces_the_recorded_observations_step_for_step() -> None:
    spec = GAMES["apple"]
    recorded = play(BotActor(spec, "humanlike", 5), seed=5)
    assert len(recorded.observations) == 900
    replayed = play(ReplayActor(recorded.actions, name="replay"), seed=5)
    assert replayed.actions == recorded.actions
    for index, (mine, theirs) in enumerate(
        zip(replayed.observations, recorded.observations, strict=True)
    ):
        assert np.array_equal(mine, theirs), f"observation {index} differs"
    assert np.array_equal(replayed.final, recorded.final)
    # A different seed does not reproduce them: the seed matters.
    other = play(ReplayActor(recorded.actions, name="replay"), seed=6)
    assert not all(
        np.array_equal(a, b) for a, b in zip(other.observations, recorded.observations, strict=True)
    )


def test_a_replay_of_a_database_episode_matches_its_stored_steps_and_ends_where_they_do(
    migrated_engine: Engine,
) -> None:
    (episode_id,) = record_bot_episodes(migrated_engine, seed=3)
    cut_episode(migrated_engine, episode_id, 40)
    with make_session_factory(migrated_engine)() as session:
        actor, seed = load_replay(session, GAMES["apple"], episode_id)
        episode = session.get_one(Episode, episode_id)
        stored = [
            np.frombuffer(blob, dtype=episode.observation_dtype)
            for blob in session.scalars(
                select(Step.observation).where(Step.episode_id == episode_id).order_by(Step.index)
            )
        ]
    assert seed == 3 and len(actor.actions) == 40
    replayed = play(actor, seed)
    assert replayed.status == "completed" and len(replayed.observations) == 40
    for index, (mine, theirs) in enumerate(zip(replayed.observations, stored, strict=True)):
        assert np.array_equal(mine.ravel(), theirs), f"observation {index} differs"

    with make_session_factory(migrated_engine)() as session:
        with pytest.raises(protocol.ProtocolError) as unknown:
            load_replay(session, GAMES["apple"], "no-such-episode")
        assert unknown.value.code == "unknown_episode"
        with pytest.raises(protocol.ProtocolError) as wrong_game:
            load_replay(session, GAMES["gopher"], episode_id)
        assert wrong_game.value.code == "unknown_episode"


def watch(client: TestClient, game: str, message: dict[str, Any]) -> dict[str, Any]:
    """Open the staff socket, send `message`, and read until the episode ends (or an error)."""
    frames = 0
    texts: list[dict[str, Any]] = []
    with client.websocket_connect(f"/ws/watch/{game}") as socket:
        socket.send_text(protocol.dumps(message))
        while True:
            received = socket.receive()
            if received.get("bytes") is not None:
                frames += 1
                seq = protocol.unpack_header(received["bytes"])[0]
                socket.send_text(protocol.dumps({"type": "ack", "seq": seq}))
                continue
            text = __import__("json").loads(received["text"])
            texts.append(text)
            if text["type"] in ("end", "error"):
                break
    return {"frames": frames, "texts": texts, "last": texts[-1]}


def test_staff_replay_an_episode_on_the_watch_socket_and_nothing_is_recorded(
    client: TestClient, migrated_engine: Engine, experimenter_user: Account, login: Any
) -> None:
    (episode_id,) = record_bot_episodes(migrated_engine)
    cut_episode(migrated_engine, episode_id, 15)
    experimenter = staff_client(client, experimenter_user, login)
    seen = watch(experimenter, "apple", {"type": "replay", "episode": episode_id})
    assert seen["texts"][0]["type"] == "episode"
    assert seen["last"] == {
        "type": "end",
        "episode": seen["texts"][0]["episode"],
        "score": seen["last"]["score"],
        "steps": 15,
        "status": "completed",
    }
    assert seen["frames"] >= 2
    with make_session_factory(migrated_engine)() as session:
        assert session.scalar(select(func.count()).select_from(Episode)) == 1

    refused = watch(experimenter, "apple", {"type": "watch", "policy": 1, "seed": None})
    assert refused["last"]["code"] == "forbidden"
    started = watch(experimenter, "apple", {"type": "start", "seed": None})
    assert started["last"]["code"] == "bad_state"
    unknown = watch(experimenter, "apple", {"type": "replay", "episode": "nope"})
    assert unknown["last"]["code"] == "unknown_episode"


def test_the_play_socket_refuses_watch_messages(client: TestClient) -> None:
    with client.websocket_connect("/ws/play/apple") as socket:
        socket.send_text(protocol.dumps({"type": "replay", "episode": "x"}))
        reply = socket.receive_json()
    assert reply["code"] == "unknown_type" and "/ws/watch/" in reply["message"]


def test_the_watch_socket_refuses_strangers_and_other_sites(
    client: TestClient, experimenter_user: Account, login: Any
) -> None:
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect) as anonymous:
        with client.websocket_connect("/ws/watch/apple") as socket:
            socket.receive_text()
    assert anonymous.value.code == 1008
    experimenter = staff_client(client, experimenter_user, login)
    with pytest.raises(WebSocketDisconnect) as foreign:
        with experimenter.websocket_connect(
            "/ws/watch/apple", headers={"origin": "https://evil.example"}
        ) as socket:
            socket.receive_text()
    assert foreign.value.code == 1008


def test_the_watch_socket_of_an_unknown_game_is_told_so_and_closed(
    client: TestClient, experimenter_user: Account, login: Any
) -> None:
    from starlette.websockets import WebSocketDisconnect

    experimenter = staff_client(client, experimenter_user, login)
    with experimenter.websocket_connect("/ws/watch/chess") as socket:
        assert socket.receive_json()["code"] == "unknown_game"
        with pytest.raises(WebSocketDisconnect) as closed:
            socket.receive_text()
    assert closed.value.code == 1008


def test_an_admin_watches_a_policy_play_live_unrecorded(
    client: TestClient, migrated_engine: Engine, admin_user: Account, login: Any, settings: Any
) -> None:
    policy_id = add_untrained_policy(migrated_engine, settings)
    admin = staff_client(client, admin_user, login)
    with admin.websocket_connect("/ws/watch/apple") as socket:
        socket.send_text(protocol.dumps({"type": "watch", "policy": policy_id, "seed": 4}))
        assert socket.receive_json()["type"] == "episode"
        frames = 0
        while frames < 3:
            received = socket.receive()
            if received.get("bytes") is not None:
                frames += 1
                seq = protocol.unpack_header(received["bytes"])[0]
                socket.send_text(protocol.dumps({"type": "ack", "seq": seq}))
        socket.send_text(protocol.dumps({"type": "stop"}))
        while (message := socket.receive_json())["type"] != "end":
            pass
    assert message["status"] == "abandoned"
    with make_session_factory(migrated_engine)() as session:
        assert session.scalar(select(func.count()).select_from(Episode)) == 0
    missing = watch(admin, "apple", {"type": "watch", "policy": policy_id + 1, "seed": None})
    assert missing["last"]["code"] == "unknown_policy"
    other_game = watch(admin, "gopher", {"type": "watch", "policy": policy_id, "seed": None})
    assert other_game["last"]["code"] == "unknown_policy"


# -- jobs ---------------------------------------------------------------------------------------


def add_job(engine: Engine, **columns: Any) -> int:
    with make_session_factory(engine)() as session:
        job = Job(kind=columns.pop("kind", "sleep"), params=columns.pop("params", {}), **columns)
        session.add(job)
        session.commit()
        return job.id


def test_the_job_feed_gives_each_job_its_fraction_phase_and_status(
    client: TestClient, migrated_engine: Engine, admin_user: Account, login: Any
) -> None:
    curve = [{"phase": "teacher", "env_steps": 1000, "mean_return": 1.5}]
    trained = add_job(
        migrated_engine,
        kind="train_dqn",
        status=JobStatus.RUNNING,
        progress={"fraction": 0.42, "phase": "teacher", "done": 420, "total": 1000,
                  "unit": "env_steps", "steps_per_second": 900.0, "curve": curve},
    )  # fmt: skip
    slept = add_job(
        migrated_engine, status=JobStatus.RUNNING, progress={"elapsed_s": 1.0, "total_s": 4.0}
    )
    done = add_job(migrated_engine, status=JobStatus.SUCCEEDED, result={"slept_s": 1})
    queued = add_job(migrated_engine)
    admin = staff_client(client, admin_user, login)
    jobs = {job["id"]: job for job in admin.get("/console/jobs.json").json()["jobs"]}
    assert jobs[trained]["fraction"] == 0.42 and jobs[trained]["phase"] == "teacher"
    assert jobs[trained]["steps_per_second"] == 900.0
    assert jobs[slept]["fraction"] == 0.25
    assert jobs[done]["fraction"] == 1.0 and jobs[done]["final"]
    assert jobs[queued]["fraction"] == 0.0 and jobs[queued]["status"] == "queued"

    detail = admin.get(f"/console/jobs/{trained}.json").json()
    assert detail["curve"] == curve and detail["policy_id"] is None
    with make_session_factory(migrated_engine)() as session:
        session.add(Policy(name="p", game="apple", algorithm="dqn", path="x.pt", job_id=trained))
        session.commit()
    assert admin.get(f"/console/jobs/{trained}.json").json()["policy_id"] is not None
    page = admin.get(f"/console/jobs/{trained}").text
    assert 'id="curve"' in page and 'id="job-retry"' in page and "train_dqn" in page
    assert admin.get("/console/jobs/999999").status_code == 404
    listing = admin.get("/console/jobs").text
    assert f'data-job-id="{trained}"' in listing and "42 %" in listing


class DemoSelectionLike(JobParams):
    """Which recorded episodes."""

    game: str | None = None
    source: list[str] = Field(default_factory=list)
    """human, bot or policy."""


class StudentParams(JobParams):
    """Train a student."""

    game: str = "apple"
    epochs: int = Field(default=3, ge=1, description="passes over the demonstrations")
    alpha: float = Field(default=0.5, ge=0, le=1)
    demos: DemoSelectionLike = Field(default_factory=DemoSelectionLike)


def test_a_launch_form_is_generated_from_the_kind_parameter_model(
    client: TestClient, admin_user: Account, login: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    kinds = {
        **console._kinds(),
        "student_like": JobKind("student_like", StudentParams, run_noop),
        "noop_like": JobKind("noop_like", NoopParams, run_noop),
    }
    monkeypatch.setattr(console, "_kinds", lambda: kinds)
    admin = staff_client(client, admin_user, login)
    page = admin.get("/console/launch/student_like").text
    for name in ("game", "epochs", "alpha", "demos.game", "demos.source"):
        assert f'data-field="{name}"' in page, name
        assert f'data-error-for="{name}"' in page, name
    assert "passes over the demonstrations" in page and "human, bot or policy." in page
    assert 'id="demo-count"' in page and "≥ 1" in page and "≤ 1" in page
    assert 'data-trains-students="false"' in page  # not one of console.STUDENT_KINDS
    student_page = admin.get("/console/launch/train_student").text
    assert 'data-trains-students="true"' in student_page and 'id="demo-warning"' in student_page
    assert 'value="3"' in page
    sleep_page = admin.get("/console/launch/sleep").text
    assert 'data-field="seconds"' in sleep_page and 'data-field="step_s"' in sleep_page
    assert 'id="demo-count"' not in sleep_page
    assert admin.get("/console/launch/nothing").status_code == 404

    groups = form_for(StudentParams)
    assert [group.name for group in groups] == ["", "demos"]
    fields = {field.name: field for group in groups for field in group.fields}
    assert fields["epochs"].kind == "integer" and fields["epochs"].minimum == 1
    assert fields["alpha"].kind == "number" and fields["alpha"].maximum == 1
    assert fields["demos.source"].kind == "list" and fields["demos.game"].nullable


# -- policies -----------------------------------------------------------------------------------


def test_policy_pages_show_the_score_table_and_serve_the_file(
    client: TestClient, migrated_engine: Engine, admin_user: Account, login: Any, settings: Any
) -> None:
    job_id = add_job(migrated_engine, kind="train_student", demo_episode_ids=["a", "b", "c"])
    teacher = add_untrained_policy(migrated_engine, settings, name="teacher")
    student = add_untrained_policy(
        migrated_engine,
        settings,
        name="student",
        alpha=0.5,
        teacher_id=teacher,
        job_id=job_id,
        params={"temperature": 0.01},
        metrics={"evaluation": {"Max": 30, "Min": 12, "Average": 21.5, "Std": 4.25}, "epochs": 3},
    )
    admin = staff_client(client, admin_user, login)
    listing = admin.get("/console/policies").text
    assert f'data-policy-id="{student}"' in listing and f'data-policy-id="{teacher}"' in listing
    assert "<td>21.5</td>" in listing and "<td>0.01</td>" in listing and "<td>3</td>" in listing
    page = admin.get(f"/console/policies/{student}").text
    assert 'id="score-table"' in page and "<td>4.25</td>" in page
    assert '"mode": "watch"' in page and f'href="/console/policies/{teacher}"' in page
    download = admin.get(f"/console/policies/{student}/file")
    assert download.status_code == 200 and len(download.content) > 100
    assert download.headers["content-disposition"].startswith("attachment")
    assert admin.get("/console/policies/999999").status_code == 404


def test_the_real_kinds_forms_keep_their_group_defaults_and_optional_groups() -> None:
    from app.tasks import KINDS

    student = {group.name: group for group in form_for(KINDS["train_student"].params_model)}
    fields = {field.name: field for field in student["demos"].fields}
    assert fields["demos.source"].kind == "choices"
    assert fields["demos.source"].default_list == ["human"]  # the group's own default
    assert "scripted bot" in fields["demos.bot"].help  # a docstring under the field
    assert not student["demos"].optional
    evaluate = {group.name: group for group in form_for(KINDS["evaluate"].params_model)}
    assert evaluate["demos"].optional and not evaluate["demos"].enabled
    assert {field.kind for field in evaluate["demos"].fields} != {"json"}

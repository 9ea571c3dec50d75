"""The jobs API: admins only on every jobs route (401 anonymous, 403 experimenters), 201
`{"id": N}`, 422 naming the field for bad parameters and an empty demo selection, listing, detail,
cancel, and the policies (read by experimenters too: their study form asks for policy ids)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, func, select

from app.db import make_session_factory
from app.models import Episode, EpisodeSource, EpisodeStatus, Policy
from app.settings import Settings
from tests.artifact_support import is_stored
from tests.conftest import Account
from tests.study_support import add_policy

ROUTES = [
    ("POST", "/api/jobs"),
    ("GET", "/api/jobs"),
    ("GET", "/api/jobs/kinds"),
    ("GET", "/api/jobs/1"),
    ("POST", "/api/jobs/1/cancel"),
]
EMPTY_LIST = "an empty list is no setting: leave the field out for its default"


@pytest.mark.parametrize(("method", "path"), ROUTES)
def test_every_route_refuses_anonymous_and_experimenters(
    client: Any,
    experimenter_user: Account,
    login: Callable[[Any, Account], None],
    method: str,
    path: str,
) -> None:
    body = {"kind": "noop", "params": {}} if method == "POST" else None
    anonymous = client.request(method, path, json=body)
    assert anonymous.status_code == 401
    assert anonymous.json()["error"]["code"] == "not_authenticated"
    login(client, experimenter_user)
    refused = client.request(method, path, json=body)
    assert refused.status_code == 403 and refused.json()["error"]["code"] == "forbidden"


def test_admins_submit_list_show_and_cancel(
    client: Any, admin_user: Account, login: Callable[[Any, Account], None]
) -> None:
    login(client, admin_user)
    created = client.post("/api/jobs", json={"kind": "sleep", "params": {"seconds": 30}})
    assert created.status_code == 201 and set(created.json()) == {"id"}
    job_id = created.json()["id"]
    listed = client.get("/api/jobs").json()["jobs"]
    assert [job["id"] for job in listed] == [job_id] and listed[0]["status"] == "queued"
    shown = client.get(f"/api/jobs/{job_id}").json()
    assert shown["kind"] == "sleep" and shown["params"]["seconds"] == 30 and shown["log"] == ""
    assert shown["created_by_id"] == admin_user.id
    cancelled = client.post(f"/api/jobs/{job_id}/cancel").json()
    assert cancelled["status"] == "cancelled"
    assert client.get("/api/jobs/999").status_code == 404
    kinds = client.get("/api/jobs/kinds").json()["kinds"]
    assert {"train_student", "evaluate", "record_demos"} <= set(kinds)
    assert "alpha" in kinds["train_student"]["params_schema"]["properties"]


def test_without_the_csrf_token_a_post_is_refused(
    client: Any, admin_user: Account, login: Callable[[Any, Account], None]
) -> None:
    login(client, admin_user)
    del client.headers["X-CSRF-Token"]
    refused = client.post("/api/jobs", json={"kind": "noop", "params": {}})
    assert refused.status_code == 403 and refused.json()["error"]["code"] == "csrf_failed"


def test_bad_parameters_are_a_422_naming_the_field(
    client: Any,
    admin_user: Account,
    login: Callable[[Any, Account], None],
    migrated_engine: Engine,
) -> None:
    login(client, admin_user)

    def problem(kind: str, params: dict[str, Any]) -> dict[str, Any]:
        response = client.post("/api/jobs", json={"kind": kind, "params": params})
        assert response.status_code == 422, response.text
        error = response.json()["error"]
        assert error["code"] == "validation_error"
        return error

    error = problem("evaluate", {"bot": "humanlike", "episodes": -3})
    assert "episodes" in error["message"]
    assert error["details"][0]["loc"] == ["params", "episodes"]
    error = problem("train_student", {"alpha": 0.5})
    assert error["details"][0]["loc"] == ["params", "teacher"]
    error = problem("train_student", {"alpha": 0.5, "teacher": 42})
    assert "no policy with id 42" in error["message"]
    assert problem("nothing", {})["details"][0]["loc"] == ["kind"]
    # No NaN or infinity (JSON's Infinity, or 1e400 read as one), and seeds a run can use.
    for body, field in (
        ('{"kind": "train_dqn", "params": {"learning_rate": Infinity}}', "learning_rate"),
        ('{"kind": "train_dqn", "params": {"learning_rate": 1e400}}', "learning_rate"),
        ('{"kind": "train_student", "params": {"temperature": NaN}}', "temperature"),
        ('{"kind": "train_student", "params": {"seed": 36893488147419103232}}', "seed"),
        ('{"kind": "evaluate", "params": {"bot": "humanlike", "seed": -1}}', "seed"),
    ):
        response = client.post(
            "/api/jobs", content=body, headers={"Content-Type": "application/json"}
        )
        assert response.status_code == 422, (body, response.text)
        assert response.json()["error"]["details"][0]["loc"] == ["params", field], body
    error = problem("train_student", {"demos": {"source": "human"}})
    assert error["details"] == [
        {"loc": ["params", "demos"], "msg": "no recorded episode matches the selection"}
    ]
    assert problem("record_demos", {"bot": "nobody"})["details"][0]["loc"] == ["params", "bot"]
    # A validator's own sentence, without pydantic's "Value error, " before it.
    assert problem("render_clips", {"study": 1, "width": 63})["details"] == [
        {"loc": ["params", "width"], "msg": "must be even (yuv420p halves both sides)"}
    ]
    # An empty list is no setting: a field whose default is a preset refuses it, naming it.
    for kind, params in (("train_dqn", {"hidden_sizes": []}), ("train_ddpg", {"hidden_sizes": []}),
                         ("train_student", {"hidden_sizes": []}),
                         ("sweep_alpha", {"alphas": [], "teacher": 1}),
                         ("reproduce", {"game": "racer", "alphas": []})):  # fmt: skip
        name = next(key for key, value in params.items() if value == [])
        details = problem(kind, params)["details"]
        assert details == [{"loc": ["params", name], "msg": EMPTY_LIST}], (kind, details)

    with make_session_factory(migrated_engine)() as session:
        episode = Episode(
            game="apple",
            game_version="1",
            source=EpisodeSource.HUMAN,
            status=EpisodeStatus.COMPLETED,
        )
        session.add(episode)
        session.commit()
        episode_id = episode.id
    created = client.post(
        "/api/jobs", json={"kind": "train_student", "params": {"demos.source": "human"}}
    )
    assert created.status_code == 201
    shown = client.get(f"/api/jobs/{created.json()['id']}").json()
    assert shown["demo_episode_ids"] == [episode_id]
    assert shown["params"]["demos"]["source"] == ["human"]


def apple_policy_file(path: Path) -> Path:
    """A small Apple policy (a hybrid: α 0.25, T 0.5, two demo episodes) saved at `path`."""
    import torch

    from agents.networks import build_network, spec_for_observations
    from agents.policy import make_policy, save_policy
    from games import GAMES

    env = GAMES["apple"].make_play_env()
    spec = spec_for_observations(env.observation_space, output_dim=9)
    torch.manual_seed(0)
    policy = make_policy(
        build_network(spec),
        game="apple",
        env_id="humanlike/Apple-v0",
        observation_space=env.observation_space,
        action_space=env.action_space,
        algorithm="distill",
        outputs="logits",
        network_spec=spec,
        hyperparameters={},
        alpha=0.25,
        temperature=0.5,
        demo_episode_ids=["a", "b"],
    )
    env.close()
    return save_policy(policy, path)


def test_policies_are_listed_and_described(
    client: Any,
    admin_user: Account,
    login: Callable[[Any, Account], None],
    migrated_engine: Engine,
    settings: Settings,
    tmp_path: Path,
) -> None:
    from app.policies import import_policy

    with make_session_factory(migrated_engine)() as session:
        row = import_policy(session, settings, apple_policy_file(tmp_path / "p.pt"), "hybrid")
        session.commit()
        policy_id = row.id
    assert client.get("/api/policies").status_code == 401
    login(client, admin_user)
    listing = client.get("/api/policies")
    listed = listing.json()["policies"]
    assert [entry["id"] for entry in listed] == [policy_id]
    answer = client.get(f"/api/policies/{policy_id}")
    shown = answer.json()
    # The file by its path in the store: where the store lies on the server is not told.
    for root in (str(settings.artifacts_dir.resolve()), str(settings.artifact_cache_dir.resolve())):
        assert root not in listing.text and root not in answer.text and "file" not in shown
    assert is_stored(settings, shown["path"])
    assert (shown["name"], shown["game"], shown["algorithm"]) == ("hybrid", "apple", "distill")
    assert (shown["alpha"], shown["temperature"], shown["teacher"]) == (0.25, 0.5, None)
    assert shown["demo_episode_ids"] == ["a", "b"]
    assert shown["path"] == f"policies/policy-{policy_id}.pt" and shown["evaluation"] is None
    assert client.get("/api/policies/999").status_code == 404


def test_experimenters_read_the_policies_but_launch_nothing(
    client: Any,
    experimenter_user: Account,
    login: Callable[[Any, Account], None],
    migrated_engine: Engine,
) -> None:
    """The study form asks for policy ids: an experimenter reads the list and a policy's
    description (`GET` only); the jobs that train them stay the admins'."""
    policy_id = add_policy(migrated_engine)
    login(client, experimenter_user)
    assert [row["id"] for row in client.get("/api/policies").json()["policies"]] == [policy_id]
    assert client.get(f"/api/policies/{policy_id}").json()["name"] == "student"
    page = client.get("/console/policies")
    assert page.status_code == 200 and f'data-policy-id="{policy_id}"' in page.text
    # Read-only: no link to the admins' pages (jobs, a policy's file), no launching.
    assert "/console/jobs" not in page.text and f"/console/policies/{policy_id}" not in page.text
    assert client.get(f"/console/policies/{policy_id}").status_code == 403
    assert client.get(f"/console/policies/{policy_id}/file").status_code == 403
    assert client.post("/api/jobs", json={"kind": "noop", "params": {}}).status_code == 403


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        ({"game": "pong"}, "There is no game called “pong”"),
        ({"hyperparameters": 5}, "hyperparameters must be"),
    ],
)
def test_importing_a_policy_whose_metadata_is_hostile_is_refused_with_a_sentence(
    migrated_engine: Engine,
    settings: Settings,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    change: dict[str, Any],
    problem: str,
) -> None:
    import torch

    from app.cli import main
    from app.policies import PolicyStoreError, import_policy

    archive = torch.load(apple_policy_file(tmp_path / "p.pt"), weights_only=True)
    archive["metadata"] = json.dumps({**json.loads(archive["metadata"]), **change})
    hostile = tmp_path / "hostile.pt"
    torch.save(archive, hostile)
    with make_session_factory(migrated_engine)() as session:
        with pytest.raises(PolicyStoreError, match=problem):
            import_policy(session, settings, hostile, "hostile")
    monkeypatch.setenv("HUMANLIKE_DATABASE_URL", settings.database_url)
    monkeypatch.setenv("HUMANLIKE_DATA_DIR", str(settings.data_dir))
    assert main(["policies", "import", str(hostile), "--name", "hostile"]) == 1
    err = capsys.readouterr().err
    assert problem in err and "Traceback" not in err
    with make_session_factory(migrated_engine)() as session:
        assert session.scalar(select(func.count()).select_from(Policy)) == 0


def test_a_hybrid_student_takes_only_a_teacher_of_its_game_and_observations(
    client: Any,
    admin_user: Account,
    login: Callable[[Any, Account], None],
    migrated_engine: Engine,
) -> None:
    """A hybrid's teacher is an RL teacher (DQN on Apple and Gopher, DDPG on the racer) that
    sees the observations its student's demonstrations hold: a behaviour-cloning student, a
    GAIL student or a teacher of other observations is refused at submission, naming
    `teacher`."""
    from agents.policy import space_to_dict
    from games import GAMES

    def observations(game: str) -> dict[str, Any]:
        env = GAMES[game].make_play_env()
        try:
            return space_to_dict(env.observation_space)
        finally:
            env.close()

    frames = {"type": "Box", "low": 0, "high": 255, "shape": [4, 84, 84], "dtype": "uint8"}
    rows = {
        "bc": Policy(name="bc", game="apple", algorithm="distill", path="policies/bc.pt",
                     params={"observation_space": observations("apple")}),
        "gail": Policy(name="gail", game="racer", algorithm="gail", path="policies/gail.pt",
                       params={"observation_space": observations("racer")}),
        "frames": Policy(name="frames", game="gopher", algorithm="dqn", path="policies/f.pt",
                         params={"observation_space": frames}),
        "dqn": Policy(name="dqn", game="apple", algorithm="dqn", path="policies/dqn.pt",
                      params={"observation_space": observations("apple")}),
    }  # fmt: skip
    with make_session_factory(migrated_engine)() as session:
        session.add_all(rows.values())
        session.commit()
        ids = {name: row.id for name, row in rows.items()}
    login(client, admin_user)

    def refused(kind: str, params: dict[str, Any]) -> str:
        response = client.post("/api/jobs", json={"kind": kind, "params": params})
        assert response.status_code == 422, response.text
        (detail,) = response.json()["error"]["details"]
        return f"{'.'.join(detail['loc'])}: {detail['msg']}"

    student = refused("train_student", {"alpha": 0.5, "teacher": ids["bc"]})
    assert student.startswith("params.teacher: ") and "'distill'" in student
    assert "'dqn'" in student
    gail = refused("train_gail", {"alpha": 0.5, "teacher": ids["gail"]})
    assert gail.startswith("params.teacher: ") and "'gail'" in gail and "'ddpg'" in gail
    sweep = refused("sweep_alpha", {"game": "apple", "teacher": ids["bc"]})
    assert sweep.startswith("params.teacher: ")
    gopher = refused("train_student", {"game": "gopher", "alpha": 0.5, "teacher": ids["frames"]})
    assert gopher.startswith("params.teacher: ") and "(4, 84, 84)" in gopher
    # The right teacher passes its check; what is refused next is the empty demo selection.
    accepted = refused("train_student", {"alpha": 0.5, "teacher": ids["dqn"]})
    assert accepted.startswith("params.demos: ")

"""Comment themes (`agents.themes`, `app.study.themes`, the `comment_themes` job).

- Planted Apple comments of four behaviours, worded many ways (another set than
  bench/perf/themes.py's, on which the threshold was chosen), come back under their behaviour's
  theme (≥ 80 %, adjusted Rand index ≥ 0.5 against the planted themes, the score comments and the
  verdicts counted as themes of their own); comments that name no behaviour go to the `none`
  group, and comments on the score, which no statistic describes, to clusters.
- The tie to behaviour: a behaviour theme takes its own statistic, a cluster the statistic that
  separates its clips from the others', and the sentence gives the source's value against the
  humans'.
- The job on a closed study of both databases: refused while open, submitted by the results page
  when missing, its themes on the page and in themes.csv (formula-safe, audit-logged); without
  the `themes` extra the page says so and the job fails saying so.

The model loads once per test session (`agents.themes.load_embedder` keeps it), and the
corpus is kept small: embedding is the slow part on a CPU.
"""

from __future__ import annotations

import csv
import io
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sklearn.metrics import adjusted_rand_score
from sqlalchemy import Engine, select

from agents.themes import (
    ANCHORS,
    NONE_THEME,
    Theme,
    best_separating,
    load_embedder,
    separation,
    theme_comments,
)
from app.db import make_session_factory
from app.jobs.kinds import JobParamsError
from app.jobs.submit import run_job_in_process, submit_job
from app.models import AuditLog, EpisodeSource, Job, JobStatus, Study, StudySource
from app.settings import Settings
from app.study.themes import THEME_COLUMNS, themes_result
from app.tasks import KINDS
from tests.study_support import add_clips, add_policy, study_body

PLANTED: dict[str, list[str]] = {
    "reaction_s": [
        "as soon as a new apple popped up it was already heading there",
        "it responded to each new apple with no delay at all",
        "there was a human-like lag before it went for the apple",
        "its reactions were too fast to be a person",
        "it noticed the new fruit a bit late, like people do",
        "instant response whenever the apple moved",
        "quick reflexes when the target changed place",
    ],
    "path_efficiency": [
        "it went straight to the apple along the shortest line",
        "the route it took was very direct",
        "it took a roundabout way and wasted moves",
        "the path curved around instead of going directly",
        "perfectly efficient paths, never a detour",
        "it drifted off course on the way to the apple",
        "went directly at the apple every time",
    ],
    "action_changes_per_s": [
        "the avatar twitched constantly",
        "lots of jerky back and forth moves",
        "it kept switching direction every few frames",
        "the motion was jittery, like someone mashing keys",
        "steady motion without flicking between directions",
        "very shaky and erratic steering of the dot",
    ],
    "idle_share": [
        "it stopped moving for a while several times",
        "it stayed still and waited at times",
        "it never paused, always on the move",
        "there were moments where it did nothing and just stood there",
        "it froze in place now and then",
    ],
    NONE_THEME: [
        "looks natural",
        "no idea",
        "pure guess",
        "seemed like a human to me",
        "probably a computer",
        "hard to say",
    ],
    "score": [
        "it got a great score",
        "very few points by the end",
        "the score went up really fast",
    ],
}
BEHAVIOURS = ["reaction_s", "path_efficiency", "action_changes_per_s", "idle_share"]


def planted() -> tuple[list[str], list[str]]:
    comments = [text for texts in PLANTED.values() for text in texts]
    truth = [key for key, texts in PLANTED.items() for _ in texts]
    return comments, truth


def test_planted_comments_come_back_under_their_behaviours_theme() -> None:
    comments, truth = planted()
    assert len(comments) >= 30
    themes = theme_comments(comments, "apple", load_embedder())
    found = [""] * len(comments)
    for theme in themes:
        for index in theme.members:
            assert found[index] == "", "a comment in two themes"
            found[index] = theme.key
    assert all(found), "a comment in no theme"
    behaviour = [i for i, key in enumerate(truth) if key in BEHAVIOURS]
    right = [i for i in behaviour if found[i] == truth[i]]
    wrong = [(truth[i], found[i], comments[i]) for i in behaviour if found[i] != truth[i]]
    assert len(right) / len(behaviour) >= 0.8, wrong
    assert adjusted_rand_score(truth, found) >= 0.5
    # The verdicts are the `none` group, which no behaviour takes; the score names none of
    # the statistics, so its comments are clustered, never put under a behaviour.
    none = [i for i, key in enumerate(truth) if key == NONE_THEME]
    assert sum(found[i] == NONE_THEME for i in none) >= len(none) - 1, [found[i] for i in none]
    assert all(found[i] not in BEHAVIOURS for i, key in enumerate(truth) if key == "score")
    # Named by a comment of their own and by words from their comments.
    for theme in themes:
        assert theme.name == comments[theme.members[0]]
        assert len(theme.similarities) == len(theme.members)
        text = " ".join(comments[i].lower() for i in theme.members)
        assert theme.words and all(word in text for word in theme.words), theme
    by_key = {theme.key: theme for theme in themes}
    assert by_key["reaction_s"].statistic == "reaction_s"
    assert by_key[NONE_THEME].statistic is None and by_key[NONE_THEME].kind == NONE_THEME


def test_comments_that_name_no_behaviour_stay_apart() -> None:
    comments = ["looks natural", "no idea", "I think a person played", "it reacted instantly"]
    themes = theme_comments(comments, "apple", load_embedder())
    groups = {theme.key: [comments[i] for i in theme.members] for theme in themes}
    assert sorted(groups[NONE_THEME]) == ["I think a person played", "looks natural", "no idea"]
    assert groups["reaction_s"] == ["it reacted instantly"]


def test_bad_input_is_refused_naming_it() -> None:
    with pytest.raises(ValueError, match="blank"):
        theme_comments(["fine", "  "], "apple", load_embedder())
    with pytest.raises(ValueError, match="no behaviour descriptions for 'chess'"):
        theme_comments(["fine"], "chess", load_embedder())
    with pytest.raises(ValueError, match="threshold"):
        theme_comments(["fine"], "apple", load_embedder(), threshold=1.5)
    assert theme_comments([], "apple", load_embedder()) == []


def test_every_game_describes_each_of_its_statistics() -> None:
    from agents.behaviour import STATISTICS

    for game, statistics in STATISTICS.items():
        assert list(ANCHORS[game]) == [statistic.name for statistic in statistics], game
        assert all(":" in line for line in ANCHORS[game].values()), game  # "topic: ..."


def test_leftovers_are_clustered_with_the_k_of_the_best_silhouette() -> None:
    from agents.themes import cluster

    rng = np.random.default_rng(0)
    centres = np.eye(8)[:3]
    vectors = np.concatenate([centre + 0.05 * rng.normal(size=(4, 8)) for centre in centres])
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    assert cluster(vectors) == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11]]
    assert cluster(vectors[:3]) == [[0, 1, 2]]  # too few to split
    assert cluster(np.tile(centres[:1], (6, 1))) == [list(range(6))]  # one point six times
    # Unrelated directions (as unrelated sentences' embeddings) are not split into themes.
    scattered = np.random.default_rng(1).normal(size=(5, 384))
    assert cluster(scattered / np.linalg.norm(scattered, axis=1, keepdims=True)) == [
        [0, 1, 2, 3, 4]
    ]
    assert cluster(np.zeros((0, 8))) == []


def test_the_separating_statistic_is_the_one_that_tells_the_clips_apart() -> None:
    # Comments 0-2 are on clips with long holds; their reaction times are like the others'.
    values = {
        "reaction_s": [0.2, 0.3, 0.25, 0.3, 0.2, 0.25],
        "hold_s": [1.5, 1.2, 1.4, 0.2, 0.3, float("nan")],
    }
    found = best_separating([0, 1, 2], values)
    assert found is not None and found[0] == "hold_s" and found[1] == pytest.approx(0.5)
    assert separation([1.0, 2.0], [1.0, 2.0]) == pytest.approx(0.0)
    assert separation([1.0], [1.0, 2.0]) is None  # too few values to say
    assert best_separating([0], {"hold_s": [1.0, float("nan"), 2.0]}) is None


def _study() -> Study:
    study = Study(id=7, name="tie", game="apple", design="single")
    study.sources = [
        StudySource(name="Human", source=EpisodeSource.HUMAN),
        StudySource(name="Hybrid", source=EpisodeSource.POLICY),
    ]
    return study


def test_a_theme_is_tied_to_behaviour_with_the_sources_value_against_the_humans() -> None:
    from app.study.themes import CommentRow

    comments = [
        CommentRow("reacts instantly", "Hybrid", "policy", "machine", "h1"),
        CommentRow("no delay at all", "Hybrid", "policy", "machine", "h2"),
        CommentRow("a human pause first", "Human", "human", "human", "p1"),
        CommentRow("holds keys for ages", "Hybrid", "policy", "human", "h1"),
        CommentRow("long steady presses", "Human", "human", "human", "p2"),
        CommentRow("looks natural", "Human", "human", "human", "p1"),
    ]
    themes = [
        Theme("reaction_s", "behaviour", [0, 1, 2], name="reacts instantly",
              statistic="reaction_s", description=ANCHORS["apple"]["reaction_s"],
              similarities=[0.6, 0.5, 0.4]),
        Theme("cluster-1", "cluster", [3, 4], name="holds keys for ages",
              similarities=[0.9, 0.9]),
        Theme(NONE_THEME, NONE_THEME, [5], name="looks natural", similarities=[0.7]),
    ]  # fmt: skip
    clips = {"h1": "Hybrid", "h2": "Hybrid", "p1": "Human", "p2": "Human"}
    values = {
        "h1": {"reaction_s": [0.0, 0.0], "hold_s": [2.0, 2.4]},
        "h2": {"reaction_s": [0.0], "hold_s": [0.1, 0.2]},
        "p1": {"reaction_s": [0.25, 0.29], "hold_s": [0.1, 0.1]},
        "p2": {"reaction_s": [0.27], "hold_s": [1.8]},
    }
    result = themes_result(
        _study(), comments, themes, clips, values, {"reaction_s": "s", "hold_s": "s"}
    )
    assert result["human"] == {"reaction_s": pytest.approx(0.27), "hold_s": pytest.approx(0.1)}
    stored = {theme["key"]: theme for theme in result["themes"]}
    assert stored["reaction_s"]["counts"] == {
        "Hybrid": {"human": 0, "machine": 2},
        "Human": {"human": 1, "machine": 0},
    }
    # The cluster's clips (h1, p2) are the long holds: hold_s tells them apart, reaction_s not.
    assert stored["cluster-1"]["statistic"] == "hold_s"
    ties = {(tie["theme"], tie["source"]): tie for tie in result["ties"]}
    assert ties["reaction_s", "Hybrid"]["sentence"] == (
        "people who called Hybrid a machine wrote about reaction time, and its reaction_s is "
        "0 s against the humans' 0.27 s"
    )
    assert ties["reaction_s", "Hybrid"]["value"] == 0.0
    assert ties["cluster-1", "Hybrid"]["answer"] == "human"
    assert ties["cluster-1", "Hybrid"]["value"] == pytest.approx(np.median([2.0, 2.4, 0.1, 0.2]))
    assert "a human source" in ties["reaction_s", "Human"]["sentence"]
    assert not any(tie["theme"] == NONE_THEME for tie in result["ties"])  # names no behaviour


SLUG = "apple-pilot"
COMMENTS = [
    "it reacted instantly to every apple",
    "no reaction delay when the apple appeared",
    '=HYPERLINK("http://example.org","the path was straight")',
    "looks natural",
]


def closed_study_with_comments(
    client: Any, engine: Engine, settings: Settings
) -> dict[str, list[str]]:
    """The Human/DQN/Scripted study, opened on stand-in clips, every item answered with one of
    `COMMENTS` in turn by two participants, closed; the comments given per source label."""
    body = study_body(add_policy(engine))
    assert client.post("/api/studies", json=body).status_code == 201
    add_clips(engine, SLUG, settings)
    assert client.post(f"/api/studies/{SLUG}/open").status_code == 200
    with make_session_factory(engine)() as session:
        with pytest.raises(JobParamsError, match="study: study_open: study 'apple-pilot' is open"):
            submit_job(session, KINDS, "comment_themes", {"study": SLUG})
    from app.models import Clip

    with make_session_factory(engine)() as session:
        rows = session.execute(
            select(Clip.token, StudySource.name).join(StudySource, Clip.source_id == StudySource.id)
        ).all()
        names = {f"/clips/{token}.mp4": name for token, name in rows}
    given: dict[str, list[str]] = {}
    count = 0
    for _ in range(2):
        person = TestClient(client.app)
        items = person.post(f"/api/s/{SLUG}/join", json={"consent": True}).json()
        for item in items["assignment"]["items"]:
            comment = COMMENTS[count % len(COMMENTS)]
            count += 1
            label = names[item["clips"][0]]
            given.setdefault(label, []).append(comment)
            reply = person.post(
                f"/api/s/{SLUG}/answers",
                json={"item": item["item"], "answer": "machine", "comment": comment},
            )
            assert reply.status_code == 201, reply.text
    assert client.post(f"/api/studies/{SLUG}/close").status_code == 200
    return given


def themes_jobs(engine: Engine) -> list[Job]:
    with make_session_factory(engine)() as session:
        jobs = list(session.scalars(select(Job).where(Job.kind == "comment_themes")))
        session.expunge_all()
        return jobs


@pytest.mark.usefixtures("one_torch_thread")
def test_the_results_page_runs_the_job_and_shows_the_themes_and_csv(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    login(client, experimenter_user)
    given = closed_study_with_comments(client, migrated_engine, settings)
    empty = client.get(f"/api/studies/{SLUG}/export/themes.csv").text
    assert empty.splitlines() == [",".join(THEME_COLUMNS)]  # no job yet, and none submitted
    assert themes_jobs(migrated_engine) == []

    page = client.get(f"/experimenter/studies/{SLUG}").text
    assert 'id="themes-pending"' in page
    jobs = themes_jobs(migrated_engine)
    assert len(jobs) == 1 and jobs[0].params["study"] == SLUG
    client.get(f"/experimenter/studies/{SLUG}")  # a second look submits nothing more
    assert len(themes_jobs(migrated_engine)) == 1

    finished = run_job_in_process(settings, KINDS, jobs[0].id)
    assert finished.status == JobStatus.SUCCEEDED, finished.error
    result = finished.result or {}
    assert result["comments"] == sum(len(texts) for texts in given.values())
    # Stand-in clips have no recorded steps: the themes stand, without behaviour values.
    assert all(value is None for value in result["human"].values())
    by_key = {theme["key"]: theme for theme in result["themes"]}
    assert "reaction_s" in by_key and NONE_THEME in by_key
    reaction = by_key["reaction_s"]["counts"]
    assert sum(cell["machine"] for cell in reaction.values()) == sum(
        texts.count(COMMENTS[0]) + texts.count(COMMENTS[1]) for texts in given.values()
    )

    page = client.get(f"/experimenter/studies/{SLUG}").text
    assert 'id="themes-summary"' in page and 'data-theme="reaction_s"' in page
    assert "reaction time" in page and "unmeasured" in page
    response = client.get(f"/api/studies/{SLUG}/export/themes.csv")
    assert response.status_code == 200
    rows = list(csv.DictReader(io.StringIO(response.text)))
    assert list(rows[0]) == THEME_COLUMNS
    assert {row["source_label"] for row in rows} == set(given)
    assert sum(int(row["judged_machine"]) for row in rows) == result["comments"]
    # A comment is a theme's name: one a spreadsheet would run is written behind a quote.
    with make_session_factory(migrated_engine)() as session:
        job = session.get_one(Job, jobs[0].id)
        planted_result = dict(job.result or {})
        planted_result["themes"] = [
            {**theme, "name": COMMENTS[2], "words": ["@sum", "plain"]}
            for theme in planted_result["themes"]
        ]
        job.result = planted_result
        session.commit()
    text = client.get(f"/api/studies/{SLUG}/export/themes.csv").text
    cells = [cell for row in csv.DictReader(io.StringIO(text)) for cell in row.values()]
    assert "'" + COMMENTS[2] in cells and "'@sum plain" in cells
    assert not any(cell[:1] in ("=", "@", "+") for cell in cells), cells
    with make_session_factory(migrated_engine)() as session:
        files = [
            entry.detail.get("file")
            for entry in session.scalars(select(AuditLog).where(AuditLog.action == "export"))
        ]
    assert files.count("themes.csv") == 3


def test_without_the_extra_the_page_says_so_and_the_job_fails_saying_so(
    client: Any,
    experimenter_user: Any,
    login: Any,
    migrated_engine: Engine,
    settings: Settings,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    login(client, experimenter_user)
    closed_study_with_comments(client, migrated_engine, settings)
    monkeypatch.setattr("app.study.themes.missing_packages", lambda: ["sentence_transformers"])
    page = client.get(f"/experimenter/studies/{SLUG}").text
    assert 'id="themes-unavailable"' in page and "humanlike[themes]" in page
    assert themes_jobs(migrated_engine) == []

    monkeypatch.setattr("agents.themes.missing_packages", lambda: ["sentence_transformers"])
    with make_session_factory(migrated_engine)() as session:
        job = submit_job(session, KINDS, "comment_themes", {"study": SLUG})
        session.commit()
        job_id = job.id
    finished = run_job_in_process(settings, KINDS, job_id)
    assert finished.status == JobStatus.FAILED
    assert "comment themes need the optional 'themes' extra" in (finished.error or "")
    page = client.get(f"/experimenter/studies/{SLUG}").text
    assert 'id="themes-failed"' in page and "sentence_transformers not installed" in page


def test_a_paired_studys_comments_speak_of_the_machine_clip(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    """In a paired study a comment is the machine clip's, and its answer says whether that clip
    was picked as the human's."""
    from app.models import Clip
    from app.study.themes import study_comments

    login(client, experimenter_user)
    body = study_body(add_policy(migrated_engine), design="paired")
    assert client.post("/api/studies", json=body).status_code == 201
    add_clips(migrated_engine, SLUG, settings)
    assert client.post(f"/api/studies/{SLUG}/open").status_code == 200
    sessions = make_session_factory(migrated_engine)
    with sessions() as session:
        rows = session.execute(
            select(Clip.token, StudySource.name).join(StudySource, Clip.source_id == StudySource.id)
        ).all()
        names = {f"/clips/{token}.mp4": name for token, name in rows}
    person = TestClient(client.app)
    items = person.post(f"/api/s/{SLUG}/join", json={"consent": True}).json()
    expected = []
    for number, item in enumerate(items["assignment"]["items"]):
        left, right = (names[clip] for clip in item["clips"])
        machine, machine_side = (right, "right") if left == "Human" else (left, "left")
        human_side = "left" if machine_side == "right" else "right"
        answer = machine_side if number % 2 == 0 else human_side
        comment = f"comment {number}"
        reply = person.post(
            f"/api/s/{SLUG}/answers",
            json={"item": item["item"], "answer": answer, "comment": comment},
        )
        assert reply.status_code == 201, reply.text
        expected.append((comment, machine, "human" if answer == machine_side else "machine"))
    assert client.post(f"/api/studies/{SLUG}/close").status_code == 200
    with sessions() as session:
        study = session.scalars(select(Study).where(Study.name == SLUG)).one()
        found = [(row.text, row.source, row.answer) for row in study_comments(session, study)]
    assert sorted(found) == sorted(expected) and {m for _, m, _ in expected} == {"DQN", "Scripted"}
    assert {a for _, _, a in expected} == {"human", "machine"}

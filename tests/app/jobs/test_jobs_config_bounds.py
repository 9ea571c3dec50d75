"""The training kinds' parameters take their bounds from the trainers' configs (agents.configs):
every bound of every such parameter is refused with the same 422 and message through the API,
the command line and the launch form's limits, and no job model writes a bound of its own for a
field a config holds.

The cases are read from the kinds' models themselves (each parameter made by
`app.jobs.kinds.config_field` names its config field), so a parameter added that way is covered
without touching this file.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from annotated_types import Ge, Gt, Le, Lt, MaxLen
from sqlalchemy import Engine

from agents import configs
from agents.configs import MAX_WIDTH, field_bounds, field_hints
from agents.pipelines.racer_recipe import RacerRecipe
from app.jobs.kinds import FromConfig, JobParamsError
from app.settings import Settings
from app.tasks import KINDS
from app.web.job_forms import form_for
from tests.conftest import Account

PROJECT_ROOT = Path(__file__).resolve().parents[3]
TRAINING_KINDS = ("train_dqn", "train_ddpg", "train_student", "train_gail", "sweep_alpha",
                  "reproduce")  # fmt: skip
REQUIRED = {"sweep_alpha": {"teacher": 1}}
"""Parameters a kind needs besides the one under test (none of them checked before the bound)."""
CONFIGS: tuple[type, ...] = (*configs.TRAINER_CONFIGS, RacerRecipe)
"""Every dataclass whose fields the kinds' parameters set."""


def config_of(kind: str, name: str) -> FromConfig | None:
    info = KINDS[kind].params_model.model_fields[name]
    return next((item for item in info.metadata if isinstance(item, FromConfig)), None)


def derived_fields() -> list[tuple[str, str, FromConfig]]:
    fields = []
    for kind in TRAINING_KINDS:
        for name in KINDS[kind].params_model.model_fields:
            source = config_of(kind, name)
            if source is not None:
                fields.append((kind, name, source))
    return fields


def _is_int(source: FromConfig) -> bool:
    hint = field_hints(source.config)[source.name]
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        hint = next(arm for arm in typing.get_args(hint) if arm is not type(None))
    return typing.get_args(hint)[0] is int


def outside(source: FromConfig) -> list[Any]:
    """Values just past each bound of the config field (for a list: one entry too many, and an
    entry past its width's bounds)."""
    whole = _is_int(source) if not _is_list(source) else True
    step = 1 if whole else 0.5
    values: list[Any] = []
    for bound in field_bounds(source.config, source.name):
        if isinstance(bound, Gt):
            values.append(bound.gt)
        elif isinstance(bound, Ge):
            values.append(bound.ge - step)  # type: ignore[operator]
        elif isinstance(bound, Lt):
            values.append(bound.lt)
        elif isinstance(bound, Le):
            values.append(bound.le + step)  # type: ignore[operator]
        elif isinstance(bound, MaxLen):
            values += [[1] * (bound.max_length + 1), [0], [MAX_WIDTH + 1]]
    return values


def _is_list(source: FromConfig) -> bool:
    return any(isinstance(bound, MaxLen) for bound in field_bounds(source.config, source.name))


CASES = [
    pytest.param(kind, name, value, id=f"{kind}.{name}={json.dumps(value)[:20]}")
    for kind, name, source in derived_fields()
    for value in outside(source)
]


def test_the_training_kinds_set_their_configs_through_config_fields() -> None:
    # Each kind sets every config field it is named after, and each with its bounds.
    covered = {(kind, name) for kind, name, _ in derived_fields()}
    assert {kind for kind, _ in covered} == set(TRAINING_KINDS)
    bounded = {
        item.name
        for config in CONFIGS
        for item in dataclasses.fields(config)
        if field_bounds(config, item.name)
    }
    for kind in TRAINING_KINDS:
        for name in KINDS[kind].params_model.model_fields:
            if name in bounded and name not in ("seed", "alphas"):  # Seed's type; α by α
                assert (kind, name) in covered, f"{kind}.{name} is a config field: config_field"
    for _, _, source in derived_fields():
        assert field_bounds(source.config, source.name), source


@pytest.mark.parametrize(("kind", "name", "value"), CASES)
def test_each_bound_of_a_config_field_refuses_the_value_past_it(
    kind: str, name: str, value: Any
) -> None:
    with pytest.raises(JobParamsError) as refused:
        KINDS[kind].parse_params({**REQUIRED.get(kind, {}), name: value})
    (field, message), *others = refused.value.problems
    assert field.split(".")[0] == name and not others, refused.value.problems
    assert message.startswith(("Input should be", "List should have")), message
    source = config_of(kind, name)
    assert source is not None
    # The trainer's own config refuses it too (its bound is the same one).
    config_value = tuple(value) if isinstance(value, list) else value
    with pytest.raises(ValueError, match=source.name):
        configs.check_value(source.name, config_value, field_hints(source.config)[source.name])


@pytest.mark.parametrize(("kind", "name", "source"), [(k, n, s) for k, n, s in derived_fields()])
def test_the_launch_forms_show_the_configs_bounds(kind: str, name: str, source: FromConfig) -> None:
    (field,) = [
        item
        for group in form_for(KINDS[kind].params_model)
        for item in group.fields
        if item.name == name
    ]
    for bound in field_bounds(source.config, source.name):
        if isinstance(bound, Gt):
            assert field.exclusive_minimum == bound.gt, (kind, name)
        elif isinstance(bound, Ge):
            assert field.minimum == bound.ge, (kind, name)
        elif isinstance(bound, Lt):
            assert field.exclusive_maximum == bound.lt, (kind, name)
        elif isinstance(bound, Le):
            assert field.maximum == bound.le, (kind, name)


def test_the_api_and_the_command_line_refuse_every_bound_alike(
    client: Any,
    admin_user: Account,
    login: Callable[[Any, Account], None],
    migrated_engine: Engine,
    settings: Settings,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from app.cli import main

    login(client, admin_user)
    monkeypatch.setenv("HUMANLIKE_DATABASE_URL", settings.database_url)
    monkeypatch.setenv("HUMANLIKE_DATA_DIR", str(settings.data_dir))
    for case in CASES:
        kind, name, value = case.values
        params = {**REQUIRED.get(kind, {}), name: value}
        with pytest.raises(JobParamsError) as expected:
            KINDS[kind].parse_params(params)
        response = client.post("/api/jobs", json={"kind": kind, "params": params})
        assert response.status_code == 422, (case.id, response.text)
        error = response.json()["error"]
        assert error["message"] == str(expected.value), case.id
        ((field, message),) = expected.value.problems
        assert error["details"] == [{"loc": ["params", *field.split(".")], "msg": message}]
        argv = ["jobs", "submit", kind]
        for key, given in params.items():
            argv += ["--param", f"{key}={json.dumps(given)}"]
        assert main(argv) == 2, case.id
        assert f"humanlike: {expected.value}" in capsys.readouterr().err, case.id


BOUND_KEYWORDS = {"gt", "ge", "lt", "le", "max_length", "min_length"}


def test_no_job_model_writes_a_bound_of_a_config_field() -> None:
    # A Field(gt=...) of its own for a parameter named like a config's field would be the bound
    # written twice; such parameters are `config_field`s (or use agents.configs' types).
    config_names = {item.name for config in CONFIGS for item in dataclasses.fields(config)}
    mapped = {name for _, name, _ in derived_fields()}
    written = []
    modules = {inspect.getmodule(KINDS[kind].params_model) for kind in TRAINING_KINDS}
    for path in sorted(Path(str(module.__file__)) for module in modules if module is not None):
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
                continue
            call = node.value
            if not (isinstance(call, ast.Call) and getattr(call.func, "id", "") == "Field"):
                continue
            keywords = {keyword.arg for keyword in call.keywords} & BOUND_KEYWORDS
            name = node.target.id
            if keywords and (name in config_names or name in mapped):
                written.append(f"{path.name}:{node.lineno} {name} {sorted(keywords)}")
    assert not written, f"bounds written again beside agents.configs: {written}"


def test_the_bounds_live_in_agents_configs_alone() -> None:
    # annotated-types' bounds are built in agents/configs.py and nowhere else in agents/.
    built = []
    for path in sorted((PROJECT_ROOT / "agents").rglob("*.py")):
        if path.name == "configs.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", "") in (
                "Gt",
                "Ge",
                "Lt",
                "Le",
                "MaxLen",
                "MinLen",
            ):
                built.append(f"{path.relative_to(PROJECT_ROOT)}:{node.lineno}")
    assert not built, built

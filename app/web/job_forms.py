"""Launch forms generated from a job kind's pydantic parameter model.

`form_for(model)` reads the model's fields (defaults, including default factories, and the
field descriptions, or the docstrings under the fields, as help text) and its JSON schema
(types, bounds, choices) and gives the fields the console's launch form renders: top-level
fields in a group of their own, each nested model (`demos: DemoSelection`) as a group of dotted
names (`demos.game`, `demos.source`) whose defaults are the group's own default.

A field's `kind` says which input it gets: `integer`, `number` (number inputs with the model's
bounds), `boolean` (a checkbox; a select of "(default)", true and false when it may be null with
a null default, the game's preset), `choice` (a select), `choices` (a list of choices: checkboxes),
`list` (comma-separated values of `item_kind`), `string`, or `json` (anything else, typed as
JSON). A nested model that may be null (`demos: DemoSelection | None`) is an `optional` group
with a switch; switched off, the form leaves it out. `static/console.js` turns the form back
into the JSON `params` object, and maps the fields a 422 names back to their inputs.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import textwrap
import typing
from dataclasses import dataclass, field
from functools import cache
from typing import Any

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined, to_jsonable_python

SCALAR_KINDS = {"integer": "integer", "number": "number", "boolean": "boolean", "string": "string"}


@dataclass
class FormField:
    name: str
    """Dotted path in `params` (`seconds`, `demos.game`)."""
    label: str
    kind: str
    help: str = ""
    required: bool = False
    nullable: bool = False
    default: Any = None
    has_default: bool = False
    choices: list[Any] = field(default_factory=list)
    item_kind: str = "string"
    minimum: float | None = None
    maximum: float | None = None
    exclusive_minimum: float | None = None
    exclusive_maximum: float | None = None

    @property
    def default_text(self) -> str:
        """The default as an input's initial text ('' for none)."""
        if not self.has_default or self.default is None:
            return ""
        if self.kind == "list":
            return ", ".join(str(item) for item in self.default)
        if self.kind == "json":
            return json.dumps(self.default)
        if isinstance(self.default, bool):
            return "true" if self.default else "false"
        return str(self.default)

    @property
    def default_list(self) -> list[Any]:
        return list(self.default) if isinstance(self.default, list | tuple) else []


@dataclass
class FormGroup:
    name: str
    """'' for the top-level fields, else the nested model's field name (`demos`)."""
    label: str
    help: str = ""
    fields: list[FormField] = field(default_factory=list)
    optional: bool = False
    """The group may be left out (`demos: DemoSelection | None`): the form has a switch."""
    enabled: bool = True
    """Whether the switch starts on (the field's default is not null)."""


def _resolve(schema: dict[str, Any], defs: dict[str, Any]) -> dict[str, Any]:
    ref = schema.get("$ref")
    if isinstance(ref, str) and ref.startswith("#/$defs/"):
        return {**defs.get(ref.removeprefix("#/$defs/"), {}), **_without(schema, "$ref")}
    return schema


def _without(schema: dict[str, Any], key: str) -> dict[str, Any]:
    return {name: value for name, value in schema.items() if name != key}


def _unwrap_optional(schema: dict[str, Any], defs: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """The schema of a value that may be null, without its null branch; and whether it may."""
    schema = _resolve(schema, defs)
    options = schema.get("anyOf") or schema.get("oneOf")
    if not options:
        return schema, schema.get("type") == "null"
    others = [_resolve(option, defs) for option in options if option.get("type") != "null"]
    nullable = len(others) < len(options)
    if len(others) == 1:
        merged = {**_without(_without(schema, "anyOf"), "oneOf"), **others[0]}
        return merged, nullable
    return {"anyOf": others}, nullable


def _choices(schema: dict[str, Any]) -> list[Any] | None:
    if "enum" in schema:
        return list(schema["enum"])
    if "const" in schema:
        return [schema["const"]]
    return None


@cache
def attribute_docs(model: type) -> dict[str, str]:
    """The docstrings written under a model's or a dataclass's fields (`x: int = 0` then
    `\"\"\"...\"\"\"`), of the class and its bases: help text for fields without a
    `Field(description=...)` (and for the bench's flags, `bench.cli`)."""
    docs: dict[str, str] = {}
    for cls in reversed(model.__mro__):
        if cls is BaseModel or not (
            dataclasses.is_dataclass(cls) or (isinstance(cls, type) and issubclass(cls, BaseModel))
        ):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for statement, following in zip(body, body[1:], strict=False):
            if (
                isinstance(statement, ast.AnnAssign)
                and isinstance(statement.target, ast.Name)
                and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)
            ):
                docs[statement.target.id] = " ".join(following.value.value.split())
    return docs


def _describe(
    name: str,
    info: FieldInfo,
    schema: dict[str, Any],
    defs: dict[str, Any],
    doc: str = "",
) -> FormField:
    schema, nullable = _unwrap_optional(schema, defs)
    label = info.title or name.rsplit(".", 1)[-1].replace("_", " ")
    described = FormField(
        name=name,
        label=str(label),
        kind="json",
        help=info.description or doc,
        required=info.is_required(),
        nullable=nullable,
    )
    if not info.is_required():
        default = info.get_default(call_default_factory=True)
        if default is not PydanticUndefined:
            described.default = to_jsonable_python(default)
            described.has_default = True
    choices = _choices(schema)
    kind = schema.get("type")
    if choices is not None:
        described.kind, described.choices = "choice", choices
    elif kind == "array":
        items, _ = _unwrap_optional(schema.get("items", {}), defs)
        item_choices = _choices(items)
        if item_choices is not None:
            described.kind, described.choices = "choices", item_choices
        elif items.get("type") in ("integer", "number", "string"):
            described.kind, described.item_kind = "list", str(items["type"])
    elif kind == "boolean" and nullable and described.default is None:
        # A checkbox cannot say "the default" (None: the game's preset); a select can.
        described.kind, described.choices = "choice", ["true", "false"]
    elif isinstance(kind, str) and kind in SCALAR_KINDS:
        described.kind = SCALAR_KINDS[kind]
    for key, attribute in (
        ("minimum", "minimum"),
        ("maximum", "maximum"),
        ("exclusiveMinimum", "exclusive_minimum"),
        ("exclusiveMaximum", "exclusive_maximum"),
    ):
        if isinstance(schema.get(key), int | float):
            setattr(described, attribute, schema[key])
    return described


def _nested_model(info: FieldInfo) -> tuple[type[BaseModel] | None, bool]:
    """The model of a nested-model field (`demos: DemoSelection`, or `DemoSelection | None`),
    and whether the field may be null."""
    annotation = info.annotation
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation, False
    options = typing.get_args(annotation)
    models = [o for o in options if isinstance(o, type) and issubclass(o, BaseModel)]
    if len(models) == 1 and len(options) == 2 and type(None) in options:
        return models[0], True
    return None, False


def form_for(model: type[BaseModel]) -> list[FormGroup]:
    """The launch form of a parameter model: its top-level fields, then one group per nested
    model field."""
    schema = model.model_json_schema()
    defs: dict[str, Any] = schema.get("$defs", {})
    properties: dict[str, Any] = schema.get("properties", {})
    top = FormGroup(name="", label="Parameters")
    groups = [top]
    docs = attribute_docs(model)
    for name, info in model.model_fields.items():
        nested, optional = _nested_model(info)
        if nested is None:
            top.fields.append(
                _describe(name, info, properties.get(name, {}), defs, docs.get(name, ""))
            )
            continue
        nested_schema, _ = _unwrap_optional(properties.get(name, {}), defs)
        nested_properties = nested_schema.get("properties", {})
        group_default = None if info.is_required() else info.get_default(call_default_factory=True)
        # The group's own default (`Field(default_factory=_human_demos)`) overrides its fields'.
        overrides = (
            group_default.model_dump(mode="json") if isinstance(group_default, BaseModel) else {}
        )
        nested_docs = attribute_docs(nested)
        group = FormGroup(
            name=name,
            label=str(info.title or name.replace("_", " ")),
            help=info.description or docs.get(name) or _own_doc(nested),
            optional=optional,
            enabled=not optional or info.is_required() or group_default is not None,
        )
        for inner_name, inner_info in nested.model_fields.items():
            described = _describe(
                f"{name}.{inner_name}",
                inner_info,
                nested_properties.get(inner_name, {}),
                defs,
                nested_docs.get(inner_name, ""),
            )
            if inner_name in overrides:
                described.default, described.has_default = overrides[inner_name], True
            group.fields.append(described)
        groups.append(group)
    return [group for group in groups if group.fields]


def _own_doc(model: type[BaseModel]) -> str:
    """A model's own docstring (not one inherited from pydantic's BaseModel)."""
    doc = model.__dict__.get("__doc__")
    return " ".join(doc.split()) if isinstance(doc, str) else ""


def kind_summary(model: type[BaseModel]) -> str:
    return _own_doc(model)

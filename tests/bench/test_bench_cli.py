"""The bench's flags come from the recipe (bench.cli): every field a flag with the recipe's
default and docstring, parsed back into the recipe, which refuses what it always refuses; and
the racer's reproduction offers them (its `--help`)."""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys

import pytest

from agents.pipelines.racer_recipe import RacerRecipe
from bench.cli import add_fields, flag, from_args


def racer_parser() -> argparse.ArgumentParser:
    """The racer recipe's flags at the reproduction's own default (the nearest obstacles)."""
    parser = argparse.ArgumentParser()
    add_fields(parser, RacerRecipe, defaults={"nearest_obstacles": 2})
    return parser


def test_every_field_is_a_flag_at_the_recipes_default_with_its_docstring() -> None:
    command_line = racer_parser()
    flags = {option for action in command_line._actions for option in action.option_strings}
    for item in dataclasses.fields(RacerRecipe):
        assert flag(item.name) in flags, item.name
    assert from_args(RacerRecipe, command_line.parse_args([])) == RacerRecipe(nearest_obstacles=2)
    assert "Plain GAIL's (α = 0) env steps." in command_line.format_help().replace("\n", " ")


def test_flags_parse_into_the_recipe_and_its_refusals_are_the_parsers_errors(
    capsys: pytest.CaptureFixture[str],
) -> None:
    command_line = racer_parser()
    argv = "--alphas 0,0.5 --no-ddpg-compile --ddpg-steps 1000 --ddpg-hidden-sizes 32,16"
    recipe = from_args(RacerRecipe, command_line.parse_args([*argv.split(), "--hybrid-steps", "5"]))
    assert recipe.alphas == (0.0, 0.5) and recipe.ddpg_compile is False
    assert (recipe.ddpg_steps, recipe.ddpg_hidden_sizes, recipe.hybrid_steps) == (1000, (32, 16), 5)
    for argv, problem in (
        (["--alphas", "0.25,0.5"], "alphas must include 0"),
        (["--ddpg-steps", "0"], "ddpg_steps must be a finite number in (0, "),
        (["--device", "tpu"], "invalid choice: 'tpu'"),
    ):
        with pytest.raises(SystemExit) as stopped:
            from_args(RacerRecipe, command_line.parse_args(argv), command_line)
        assert stopped.value.code == 2
        assert problem in capsys.readouterr().err, argv


def test_the_racer_reproduction_offers_every_field_at_its_own_default() -> None:
    shown = subprocess.run(
        [sys.executable, "-m", "bench.paper.reproduce_racer", "--help"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for item in dataclasses.fields(RacerRecipe):
        assert flag(item.name) in shown, item.name
    # The script's own default and help: the nearest obstacles in the observation.
    assert "racer demos hold (default: 2)" in " ".join(shown.split())

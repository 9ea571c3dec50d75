"""The bench's flags come from the recipe (bench.cli): every field a flag with the recipe's
default and docstring, parsed back into the recipe, which refuses what it always refuses."""

from __future__ import annotations

import dataclasses

import pytest

from agents.pipelines.racer_recipe import RacerRecipe
from bench.cli import flag, from_args
from bench.reproduce_racer import parser


def test_the_racer_reproductions_flags_are_the_recipes_fields_at_its_defaults() -> None:
    command_line = parser()
    flags = {option for action in command_line._actions for option in action.option_strings}
    for item in dataclasses.fields(RacerRecipe):
        assert flag(item.name) in flags, item.name
    # The script's own default: the nearest obstacles in the observation.
    assert from_args(RacerRecipe, command_line.parse_args([])) == RacerRecipe(nearest_obstacles=2)
    assert "Plain GAIL's (α = 0) env steps." in command_line.format_help().replace("\n", " ")


def test_flags_parse_into_the_recipe_and_its_refusals_are_the_parsers_errors(
    capsys: pytest.CaptureFixture[str],
) -> None:
    command_line = parser()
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

"""Why behaviour cloning scores far below the heuristic bot on Gopher: what the bot's demos hold
once blocked into agent steps, what BC learns of it, and what the agent's timing can express.

    OMP_NUM_THREADS=1 python -m bench.paper.gopher_bc_gap --episodes 100 --demo-steps 16000,64000

It prints, for the `GOPHER` recipe's demonstrations (`demo_steps` agent steps of the bot at seed
0, blocked by `games.gopher.demo_to_agent_steps`):

1. the share of each action among the demo's agent steps;
2. BC's (α = 0, the recipe's student) accuracy on its held-out frames, and its recall of the
   fire actions there (the share of held-out fire steps it labels with a fire action);
3. BC's score and the share of fire actions in its own play;
4. the bot's rule moved to agent steps, scored on the agent env: it reads the agent's
   observation once per step and picks the walk the bot would, with fire either on every
   close step (`held`: what the blocked labels say, so what a perfect BC would do), on every
   other close step (`alternate`: a release between presses, which the shovel needs), or never;
5. the bot itself on the same evaluation episodes, playing the 60 frames/s play env.

Every score is over the recipe's evaluation episodes (`EVAL_SEED`), `--episodes` of them.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

import numpy as np
import torch

from agents import distill
from agents.evaluate import ScoreSummary, evaluate_policy
from agents.pipelines import discrete
from games import gopher

FIRE_ACTIONS = {
    index for index, meaning in enumerate(gopher.action_meanings()) if "FIRE" in meaning
}


class AgentStepBot:
    """The heuristic bot's walk-and-fire rule deciding once per agent step (4 frames)."""

    def __init__(self, fire: str) -> None:
        self.fire, self.key_map = fire, gopher.GopherKeyMap()
        self.steps = 0

    def act(self, observations: np.ndarray) -> np.ndarray:
        actions = []
        for ram in observations:
            self.steps += 1
            keys, close = gopher.HeuristicBot.walk_and_reach(ram)
            if close and (self.fire == "held" or (self.fire == "alternate" and self.steps % 2)):
                keys.add(" ")
            actions.append(self.key_map(frozenset(keys)))
        return np.asarray(actions)


class CountingActor:
    """A policy whose actions are counted, to see how often it fires in its own play."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.actions = policy, np.zeros(len(gopher.action_meanings()), dtype=int)

    def act(self, observations: np.ndarray) -> np.ndarray:
        actions = np.asarray(self.policy.act(observations))
        self.actions += np.bincount(actions, minlength=len(self.actions))
        return actions


def show(label: str, summary: ScoreSummary) -> None:
    print(f"{label}: {summary.average:.1f} ± {summary.std:.1f} over {summary.episodes} episodes")


def fire_share(counts: np.ndarray) -> float:
    return float(sum(counts[index] for index in FIRE_ACTIONS) / counts.sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--demo-steps", default="16000")
    args = parser.parse_args()
    torch.set_num_threads(1)
    recipe = dataclasses.replace(discrete.GOPHER, episodes=args.episodes)
    evaluation = recipe.evaluation()
    meanings = gopher.action_meanings()

    for demo_steps in (int(value) for value in args.demo_steps.split(",")):
        demos = discrete.record_demonstrations(
            dataclasses.replace(recipe, demo_steps=demo_steps), seed=discrete.run_seeds(0)[0]
        )
        frames = demos.transitions()
        counts = np.bincount(frames.actions, minlength=len(meanings))
        mix = ", ".join(
            f"{meaning} {count / counts.sum():.1%}"
            for meaning, count in zip(meanings, counts, strict=True)
        )
        print(f"{demo_steps:,} demo steps in {len(demos)} episodes; actions: {mix}")
        config = dataclasses.replace(recipe.distill, alpha=0.0, device="cpu")
        result = distill.train(config, demos)
        _, test = distill.split_demo_frames(len(frames.actions), config.test_fraction, config.seed)
        predicted = np.asarray(result.policy.act(frames.observations[test]))
        truth = frames.actions[test]
        fired = np.isin(truth, list(FIRE_ACTIONS))
        print(
            f"BC: held-out accuracy {np.mean(predicted == truth):.3f} (always the commonest "
            f"action: {np.mean(truth == np.bincount(truth).argmax()):.3f}); held-out fire steps "
            f"{fired.mean():.1%}, labelled with a fire action by BC "
            f"{np.isin(predicted[fired], list(FIRE_ACTIONS)).mean():.1%}"
        )
        actor = CountingActor(result.policy)
        show(
            f"BC from {demo_steps:,} steps",
            evaluate_policy(actor, "gopher", recipe.episodes, **evaluation),
        )
        print(f"  BC fires on {fire_share(actor.actions):.1%} of its own steps")

    for fire in ("held", "alternate", "never"):
        bot = AgentStepBot(fire)
        counter = CountingActor(bot)
        summary = evaluate_policy(
            counter, "gopher", recipe.episodes, **{**evaluation, "num_envs": 1}
        )
        show(f"bot's rule at agent steps, fire {fire}", summary)
        print(f"  fires on {fire_share(counter.actions):.1%} of its steps")
    show("the bot at 60 frames/s", discrete.score_demonstrator(recipe, seed=discrete.EVAL_SEED))


if __name__ == "__main__":
    main()

"""Gopher's DQN teacher under its well-founded variants, each scored as the `reproduce` job
scores a teacher: the best of its checkpoints on the selection episodes, then that checkpoint
on the rows' evaluation episodes, beside the heuristic bot on the same episodes.

    OMP_NUM_THREADS=1 nice -n 5 python -m bench.paper.gopher_teachers --steps 1000000 \\
        --variant double_q=true,n_step=3 --out bench/out/gopher-teachers/double-n3.json

Each `--variant` is `name=value` pairs of `agents.dqn.DQNConfig` over the `GOPHER` recipe's
teacher (`agents.pipelines.discrete.GOPHER`). It writes one JSON per run (the settings, the
checkpoints' selection scores, the kept checkpoint's and the bot's scores, the wall time), so
that a table of variants can be put together from runs made apart. This is a search for a
teacher; the table itself comes from the `reproduce` job with the variant's `teacher_*`
settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import torch

from agents.pipelines import discrete
from agents.pipelines.common import welch_test


def parse_variant(text: str) -> dict[str, Any]:
    """`double_q=true,n_step=3` as DQNConfig overrides, each value typed like the field's."""
    fields = {field.name: field for field in dataclasses.fields(discrete.GOPHER.dqn)}
    overrides: dict[str, Any] = {}
    for pair in filter(None, text.split(",")):
        name, _, value = pair.partition("=")
        if name not in fields:
            raise SystemExit(f"--variant: {name!r} is not a DQNConfig setting")
        current = getattr(discrete.GOPHER.dqn, name)
        if isinstance(current, bool):
            if value not in ("true", "false"):
                raise SystemExit(f"--variant: {name} takes true or false, got {value!r}")
            overrides[name] = value == "true"
        else:
            overrides[name] = type(current)(value)
    return overrides


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--eval-every", type=int, default=100_000)
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    parser.add_argument("--variant", default="", help="DQNConfig overrides, name=value,...")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    overrides = parse_variant(args.variant)
    dqn = dataclasses.replace(
        discrete.GOPHER.dqn,
        total_steps=args.steps,
        eval_every=args.eval_every,
        seed=args.seed,
        device="cpu",
        **overrides,
    )
    recipe = dataclasses.replace(
        discrete.GOPHER,
        dqn=dqn,
        episodes=args.episodes,
        eval_num_envs=min(discrete.GOPHER.eval_num_envs, args.episodes),
    )
    started = time.perf_counter()

    def report(progress: Any) -> None:
        point = progress.point or {}
        print(
            f"{progress.done:,} steps, {point.get('steps_per_second', 0):.0f} steps/s, "
            f"return {point.get('mean_return', 0):.0f}",
            flush=True,
        )

    result = discrete.train_teacher(recipe, progress=report)
    train_s = time.perf_counter() - started
    teacher = discrete.evaluate_teacher(recipe, result.policy)
    bot = discrete.score_demonstrator(recipe, seed=discrete.run_seeds(args.seed)[1])
    test = welch_test(teacher, bot)
    record = {
        "variant": overrides,
        "steps": args.steps,
        "seed": args.seed,
        "eval_every": args.eval_every,
        "selection": result.metrics["evaluations"],
        "kept": result.policy.metadata.get("checkpoint"),
        "teacher": dataclasses.asdict(teacher),
        "bot": dataclasses.asdict(bot),
        "welch": dataclasses.asdict(test),
        "train_s": train_s,
        "steps_per_second": result.metrics["steps_per_second"],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1))
    print(
        f"{overrides}: teacher {teacher.average:.1f} ± {teacher.std:.1f} against the bot's "
        f"{bot.average:.1f} (difference {test.difference:+.1f}, p = {test.p_value:.3f}); kept "
        f"{record['kept']}; {train_s:.0f} s",
        flush=True,
    )


if __name__ == "__main__":
    main()

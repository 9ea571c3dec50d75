"""Speed of this tree against another revision of it, side by side in one run.

A refactor must not cost speed. This checks out `--base` (a commit, tag or branch) into a
temporary git worktree and runs the same probes in a fresh interpreter per tree, the two trees
interleaved repeat by repeat so that a busy machine slows both alike. Each probe reports env
steps per second of process CPU time (the code's own cost, whatever else holds the cores) and of
wall time; the table gives the medians and the ratio this tree / base.

Probes (each bounded by a fixed number of steps):

- `apple_env`, `racer_env`: the games' own batched envs (256 games), random actions.
- `dqn_apple`: `agents.dqn.train` on Apple (the `apple_config` preset, 20,000 env steps).
- `ddpg_racer`: `agents.ddpg.train` on the racer (8 cars, 8 updates per batched step,
  8,000 env steps after 2,000 of warm-up).

The probes call only what both trees have (`gym.make_vec`, the configs, `train(config)`), so
the base may be any revision since the trainers existed.

    nice -n 10 python -m bench.perf.compare_revisions --base 0eb7366 [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.paths import PROJECT_ROOT

PROBE = r"""
import json, sys, time
import numpy as np
import torch

torch.set_num_threads(1)
name = sys.argv[1]

def timed(run):
    wall, cpu = time.perf_counter(), time.process_time()
    steps = run()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {"steps": steps, "wall_s": wall, "cpu_s": cpu}

def env_probe(env_id, action):
    import gymnasium as gym
    import games  # noqa: F401
    envs = gym.make_vec(env_id, num_envs=256, vectorization_mode="vector_entry_point")
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = [action(rng) for _ in range(400)]
    def run():
        for batch in actions:
            envs.step(batch)
        return 256 * len(actions)
    return timed(run)

if name == "apple_env":
    result = env_probe("humanlike/Apple-v0", lambda rng: rng.integers(0, 9, 256))
elif name == "racer_env":
    result = env_probe(
        "humanlike/Racer-v0", lambda rng: rng.uniform(-1, 1, (256, 2)).astype(np.float32)
    )
elif name == "dqn_apple":
    from agents import dqn
    config = dqn.apple_config(total_steps=20_000, device="cpu", seed=0)
    result = timed(lambda: (dqn.train(config), config.total_steps)[1])
elif name == "ddpg_racer":
    from agents import ddpg
    config = ddpg.DDPGConfig(
        num_envs=8, gradient_steps=8, total_steps=10_000, learning_starts=2_000,
        hidden_sizes=(64, 64), device="cpu", seed=0,
    )
    result = timed(lambda: (ddpg.train(config), config.total_steps)[1])
else:
    raise SystemExit(f"unknown probe {name}")
print(json.dumps(result))
"""

PROBES = ("apple_env", "racer_env", "dqn_apple", "ddpg_racer")


def run_probe(tree: Path, probe: str) -> dict[str, float]:
    completed = subprocess.run(
        [sys.executable, "-c", PROBE, probe],
        cwd=tree,
        env={"PYTHONPATH": str(tree), "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy"},
        capture_output=True,
        text=True,
        check=True,
    )
    result: dict[str, float] = json.loads(completed.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the revision to compare against")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--probes", nargs="*", default=list(PROBES), choices=PROBES)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        base = Path(scratch) / "base"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(base), args.base],
            cwd=PROJECT_ROOT,
            check=True,
            capture_output=True,
        )
        try:
            rates: dict[tuple[str, str, str], list[float]] = {}
            for repeat in range(args.repeats):
                for probe in args.probes:
                    for label, tree in (("base", base), ("this", PROJECT_ROOT)):
                        result = run_probe(tree, probe)
                        for clock in ("cpu_s", "wall_s"):
                            rate = result["steps"] / result[clock]
                            rates.setdefault((probe, label, clock), []).append(rate)
                print(f"repeat {repeat + 1} of {args.repeats} done", file=sys.stderr, flush=True)
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(base)], cwd=PROJECT_ROOT, check=False
            )
    print(f"| probe | base {args.base} (steps/s, CPU) | this tree | ratio | wall ratio |")
    print("|---|---|---|---|---|")
    for probe in args.probes:
        medians = {
            (label, clock): statistics.median(rates[(probe, label, clock)])
            for label in ("base", "this")
            for clock in ("cpu_s", "wall_s")
        }
        print(
            f"| {probe} | {medians[('base', 'cpu_s')]:,.0f} | {medians[('this', 'cpu_s')]:,.0f} "
            f"| {medians[('this', 'cpu_s')] / medians[('base', 'cpu_s')]:.2f} "
            f"| {medians[('this', 'wall_s')] / medians[('base', 'wall_s')]:.2f} |"
        )


if __name__ == "__main__":
    main()

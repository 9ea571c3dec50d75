"""What running a training as a job costs, against calling the library directly, written to
`docs/benchmarks.md` (`## Jobs overhead`).

    nice -n 10 python -m bench.perf.jobs_overhead [--repeats 5] [--steps 30000]

The same DQN training on Apple (`agents.dqn.apple_config` at `--steps` env steps, 16 envs, the
same seed) is run two ways, interleaved in one process (direct, job, direct, job, ...) so that
both see the same machine:

- **direct**: `agents.dqn.train(config)`, no progress callback, no stop, no checkpoint;
- **job**: a `train_dqn` job on a SQLite database, claimed and run as a worker runs it
  (`app.jobs.submit.run_job_in_process`: the claim, the heartbeat thread writing progress to the
  database every `--heartbeat` s, a checkpoint of the whole state every `--checkpoint-every`
  s, the policy file and row at the end).

Reported: the wall seconds of each (the job's from its submission to its finished row) and the
CPU seconds of this process over the same span (every thread: the heartbeat's and the database
writes' included; steadier than wall time on a shared machine), their medians, and the overhead
`job / direct − 1` of the medians and of each pair. Torch on one thread, as a worker runs it
(`HUMANLIKE_TORCH_THREADS`).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from app.db import make_engine, make_session_factory, migrate
from app.jobs.submit import run_job_in_process, submit_job
from app.models import JobStatus
from app.settings import load_settings
from app.tasks import KINDS
from app.tasks.training import TrainDQNParams, dqn_config
from bench.doc_sections import publish
from bench.paths import BENCHMARKS_MD

HEADING = "Jobs overhead"


def job_params(steps: int, seed: int) -> dict[str, Any]:
    return {
        "game": "apple",
        "total_steps": steps,
        "num_envs": 16,
        "learning_starts": min(2_000, steps // 4),
        "log_interval": max(1_000, steps // 20),
        "seed": seed,
        "device": "cpu",
    }


def run_direct(params: dict[str, Any]) -> tuple[float, float]:
    """Wall and CPU seconds."""
    from agents import dqn

    config = dqn_config(TrainDQNParams.model_validate(params), "cpu")
    started, cpu = time.perf_counter(), time.process_time()
    dqn.train(config)
    return time.perf_counter() - started, time.process_time() - cpu


def run_as_job(settings: Any, sessions: Any, params: dict[str, Any]) -> tuple[float, float]:
    """Wall and CPU seconds."""
    started, cpu = time.perf_counter(), time.process_time()
    with sessions() as session:
        job_id = submit_job(session, KINDS, "train_dqn", params).id
        session.commit()
    job = run_job_in_process(settings, KINDS, job_id, session_factory=sessions)
    elapsed = time.perf_counter() - started, time.process_time() - cpu
    if job.status != JobStatus.SUCCEEDED:
        raise RuntimeError(f"the job ended {job.status.value}: {job.error}")
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--heartbeat", type=float, default=5.0, help="seconds between beats")
    parser.add_argument(
        "--checkpoint-every", type=float, default=2.0, help="seconds between checkpoints"
    )
    parser.add_argument("--no-write", action="store_true", help="print, leave the docs alone")
    args = parser.parse_args()
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory(prefix="jobs-overhead-") as scratch:
        data_dir = Path(scratch)
        url = f"sqlite:///{data_dir / 'bench.db'}"
        migrate(url)
        settings = load_settings(
            data_dir=data_dir,
            database_url=url,
            secret_key="bench",
            worker_heartbeat_s=args.heartbeat,
            checkpoint_every_s=args.checkpoint_every,
            device="cpu",
        )
        sessions = make_session_factory(make_engine(url))
        params = job_params(args.steps, args.seed)
        run_direct(job_params(2_000, args.seed))  # warm-up: imports, first allocations
        direct: list[tuple[float, float]] = []
        job: list[tuple[float, float]] = []
        for repeat in range(args.repeats):
            direct.append(run_direct(params))
            job.append(run_as_job(settings, sessions, params))
            print(f"repeat {repeat + 1}: direct {direct[-1]} s, job {job[-1]} s (wall, CPU)")

    def overheads(which: int) -> tuple[list[float], float, float, float]:
        a = [run[which] for run in direct]
        b = [run[which] for run in job]
        ratios = [y / x - 1 for x, y in zip(a, b, strict=True)]
        median_a, median_b = statistics.median(a), statistics.median(b)
        return ratios, median_a, median_b, median_b / median_a - 1

    wall_ratios, median_direct, median_job, overhead = overheads(0)
    cpu_ratios, cpu_direct, cpu_job, cpu_overhead = overheads(1)
    rows = "\n".join(
        f"| {index + 1} | {a[0]:.2f} | {b[0]:.2f} | {wall:+.1%} | {a[1]:.2f} | {b[1]:.2f} "
        f"| {cpu:+.1%} |"
        for index, (a, b, wall, cpu) in enumerate(
            zip(direct, job, wall_ratios, cpu_ratios, strict=True)
        )
    )
    median_row = (
        f"| **median** | **{median_direct:.2f}** | **{median_job:.2f}** | **{overhead:+.1%}** "
        f"| **{cpu_direct:.2f}** | **{cpu_job:.2f}** | **{cpu_overhead:+.1%}** |"
    )
    body = f"""`python -m bench.perf.jobs_overhead --repeats {args.repeats} --steps {args.steps}`
(bench/perf/jobs_overhead.py): a DQN on Apple ({args.steps:,} env steps, 16 envs, seed {args.seed},
torch on one thread) trained by calling `agents.dqn.train` directly and as a `train_dqn` job
run as a worker runs it (SQLite, progress written every {args.heartbeat:g} s, a checkpoint every
{args.checkpoint_every:g} s, the policy registered), interleaved, {args.repeats} repeats.

| repeat | direct wall (s) | job wall (s) | overhead | direct CPU (s) | job CPU (s) | overhead |
|---|---|---|---|---|---|---|
{rows}
{median_row}

Median of the per-pair overheads: wall {statistics.median(wall_ratios):+.1%}, CPU
{statistics.median(cpu_ratios):+.1%} (target: at most +5 % of wall time).
"""
    publish(BENCHMARKS_MD, HEADING, body, write=not args.no_write)


if __name__ == "__main__":
    main()

"""`humanlike bot record` and `humanlike export demos`: bots through the same door, and datasets.

    humanlike bot record --game apple --bot humanlike --episodes 20 [--seed 0]
    humanlike bot record --game apple --policy-id 3 --episodes 20 [--seed 0]
    humanlike export demos --game apple --source human --format minari|npz --out PATH
        [--status completed ...] [--since 2026-01-01] [--until 2026-02-01]
        [--participant ID ...] [--episode ID ...]

`bot record` is a shortcut for the `record_demos` job kind (`app.tasks.recording`), run in this
process: it plays a game's scripted demonstrator (`GameSpec.bots`) through the very
session code people play through (`app.play.session.PlaySession`: the game's key map, the step
loop, the recorder), only on a clock that does not wait for wall time. The bot needs the env's
observation and info, which a socket client never receives, hence in-process. Its episodes are
stored with source `bot` and the bot's name, so they are never mistaken for human data.
With `--policy-id` a trained policy (a `policies` row; its file under the artifact store,
loaded with `agents.policy.load_policy`) plays instead, stored with source `policy` and the
policy's id.

`export demos` selects recorded episodes (`app.demos.select_episodes`) and writes a Minari
dataset (under `--out`, which becomes Minari's datasets root) or one `.npz` file.
"""

from __future__ import annotations

import argparse
from datetime import UTC, datetime
from pathlib import Path

from app.cli_support import CommandError, say_following
from app.db import open_database
from app.demos import DemoError, export_minari, export_npz, load_demos, select_episodes
from app.jobs.kinds import JobParamsError
from app.jobs.submit import run_job_in_process, submit_job
from app.models import JobStatus
from app.settings import get_settings
from app.tasks import KINDS
from games import GAMES


def add_commands(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    bot = subparsers.add_parser("bot", help="record a game's scripted demonstrators")
    bot_commands = bot.add_subparsers(dest="bot_command", required=True)
    record = bot_commands.add_parser("record", help="play and record episodes of a bot")
    record.add_argument("--game", required=True, choices=sorted(GAMES))
    player = record.add_mutually_exclusive_group(required=True)
    player.add_argument("--bot", help="a scripted bot of the game, e.g. humanlike")
    player.add_argument("--policy-id", type=int, help="a trained policy (`policies` row)")
    record.add_argument("--episodes", type=_positive_int, default=20)
    record.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED+i")
    record.set_defaults(handler=command_bot_record)

    export = subparsers.add_parser("export", help="export recorded data")
    export_commands = export.add_subparsers(dest="export_command", required=True)
    demos = export_commands.add_parser("demos", help="demonstrations as Minari or .npz")
    demos.add_argument("--game", required=True, choices=sorted(GAMES))
    demos.add_argument("--source", action="append", choices=["human", "bot", "policy"], default=[])
    demos.add_argument(
        "--status",
        action="append",
        choices=["completed", "interrupted", "abandoned", "running"],
        default=[],
        help="episode statuses to include (default: completed)",
    )
    demos.add_argument("--since", type=_date, help="started on or after (ISO date or time, UTC)")
    demos.add_argument("--until", type=_date, help="started before (ISO date or time, UTC)")
    demos.add_argument("--participant", type=int, action="append", default=[])
    demos.add_argument("--episode", action="append", default=[])
    demos.add_argument("--format", required=True, choices=["minari", "npz"])
    demos.add_argument("--out", required=True, type=Path)
    demos.set_defaults(handler=command_export_demos)


def _positive_int(value: str) -> int:
    number = int(value)
    if number < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {number}")
    return number


def _date(value: str) -> datetime:
    try:
        moment = datetime.fromisoformat(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an ISO date or time: {value!r}") from None
    return moment if moment.tzinfo else moment.replace(tzinfo=UTC)


def command_bot_record(args: argparse.Namespace) -> int:
    """A shortcut for `humanlike jobs run record_demos ...` (one code path for recordings)."""
    settings = get_settings()
    player = {"bot": args.bot} if args.bot is not None else {"policy": args.policy_id}
    params = {"game": args.game, "episodes": args.episodes, "seed": args.seed, **player}
    with open_database(settings.database_url) as factory:
        with factory() as session:
            try:
                job_id = submit_job(session, KINDS, "record_demos", params).id
            except JobParamsError as error:
                raise CommandError(str(error)) from None
            session.commit()
        job = run_job_in_process(
            settings, KINDS, job_id, session_factory=factory, on_follow=say_following
        )
    if job.status != JobStatus.SUCCEEDED or job.result is None:
        raise CommandError(f"recording job {job_id} {job.status.value}: {job.error}")
    result = job.result
    for episode_id, seed, score in zip(
        result["episode_ids"], result["seeds"], result["scores"], strict=True
    ):
        print(f"{episode_id}\tseed {seed}\tscore {score:g}")
    label = (
        f"bot {result['player']!r} (source bot)"
        if result["source"] == "bot"
        else f"policy {result['player']!r} (source policy)"
    )
    print(
        f"recorded {result['episodes']} {args.game} episodes of {label}: "
        f"score mean {result['average']:.2f}, std {result['std']:.2f}"
    )
    return 0


def command_export_demos(args: argparse.Namespace) -> int:
    settings = get_settings()
    try:
        with open_database(settings.database_url) as sessions, sessions() as session:
            episodes = select_episodes(
                session,
                args.game,
                sources=args.source,
                statuses=args.status or ["completed"],
                started_after=args.since,
                started_before=args.until,
                participant_ids=args.participant,
                episode_ids=args.episode,
            )
            demos = load_demos(session, episodes)
        if args.format == "npz":
            path = export_npz(demos, args.out)
            print(f"wrote {len(demos)} episodes, {sum(map(len, demos))} steps to {path}")
        else:
            dataset_id = export_minari(demos, args.out)
            print(
                f"wrote Minari dataset {dataset_id} ({len(demos)} episodes, "
                f"{sum(map(len, demos))} steps) under {args.out}; load it with "
                f"MINARI_DATASETS_PATH={args.out} and minari.load_dataset({dataset_id!r})"
            )
    except DemoError as error:
        raise CommandError(str(error)) from None
    return 0

"""`humanlike bot record` and `humanlike export demos`: bots through the same door, and datasets.

    humanlike bot record --game apple --bot humanlike --episodes 20 [--seed 0]
    humanlike bot record --game apple --policy-id 3 --episodes 20 [--seed 0]
    humanlike export demos --game apple --source human --format minari|npz --out PATH
        [--status completed ...] [--since 2026-01-01] [--until 2026-02-01]
        [--participant ID ...] [--episode ID ...]

`bot record` plays a game's scripted demonstrator (`GameSpec.bots`) in-process through the very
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
import asyncio
import statistics
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.cli_support import CommandError
from app.db import open_database
from app.settings import get_settings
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
    from app.play.recorder import Recorder
    from app.play.session import FastClock, PlaySession

    settings = get_settings()
    with open_database(settings.database_url) as factory:
        make_actor, label = _actor_factory(args, factory)
        recorder = Recorder(factory, server_instance=f"cli-{uuid.uuid4().hex}")
        recorder.start()

        async def play_all() -> list[PlaySession]:
            sessions = []
            for index in range(args.episodes):
                seed = args.seed + index
                session = PlaySession(
                    GAMES[args.game],
                    make_actor(seed),
                    recorder,
                    seed=seed,
                    clock=FastClock(),
                )
                session.start()
                await session.done.wait()
                sessions.append(session)
            return sessions

        try:
            sessions = asyncio.run(play_all())
        finally:
            recorder.stop()
    scores = [session.score for session in sessions]
    for session in sessions:
        print(f"{session.episode_id}\tseed {session.seed}\tscore {session.score:g}")
    spread = statistics.pstdev(scores) if len(scores) > 1 else 0.0
    print(
        f"recorded {len(sessions)} {args.game} episodes of {label}: "
        f"score mean {statistics.fmean(scores):.2f}, std {spread:.2f}"
    )
    return 0


def _actor_factory(
    args: argparse.Namespace, factory: sessionmaker[Session]
) -> tuple[Callable[[int], Any], str]:
    """How to make each episode's actor, and how to name it in the summary."""
    from app.play.actors import BotActor, PolicyActor

    spec = GAMES[args.game]
    if args.bot is not None:
        if args.bot not in spec.bots:
            known = sorted(spec.bots)
            raise CommandError(f"game {args.game!r} has no bot {args.bot!r}; it has {known}")
        return (lambda seed: BotActor(spec, args.bot, seed=seed)), f"bot {args.bot!r} (source bot)"

    from agents.policy import load_policy
    from app.models import Policy

    with factory() as session:
        row = session.get(Policy, args.policy_id)
        if row is None:
            raise CommandError(f"no policy with id {args.policy_id}")
        name, game, path = row.name, row.game, get_settings().artifacts_dir / row.path
    if game != args.game:
        raise CommandError(f"policy {args.policy_id} plays {game!r}, not {args.game!r}")
    policy = load_policy(path, game=game)
    actor = PolicyActor(policy, name, policy_id=args.policy_id)
    return (lambda seed: actor), f"policy {name!r} (source policy)"


def command_export_demos(args: argparse.Namespace) -> int:
    from app.demos import DemoError, export_minari, export_npz, load_demos, select_episodes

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

"""Resume anywhere: an episode whose server process died is rebuilt on the process the
participant's new socket reaches, by replaying its seed and stored actions.

`EpisodeStore.load` reads what the rebuild needs (`EpisodeHistory`) and refuses with the play
protocol's codes: `unknown_episode` when the episode is not the participant's, is over, waited
longer than the resume timeout, or its owner is still alive (the proxy sends a participant to
the process that holds the game while it lives: the client's retry reaches it); `wrong_game`
for another game's socket; `not_replayable` for an episode of another game version or without
a seed, or whose stored steps have a gap. The caller replays it (`PlaySession.replay`, which
checks the replay against the stored rewards and last observation), then `claim`s it: one
compare-and-set on the episode's status and owner, so of two processes rebuilding the same
episode only one wins, and the episode goes on at its first unstored step, written by its new
owner alone. Its dead owner's last unwritten batch (at most about a second) is lost; no step is
recorded twice.

Episodes a dead process left are `running` until a sweep marks them `interrupted`
(`flags.ended_by = "server_died"`); either way they can be resumed within the resume timeout of
their last stored step, and a resumed one is `running` again without that flag.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.db import updated_rows
from app.models import Episode, EpisodeEvent, EpisodeSource, EpisodeStatus, Step
from app.play import protocol
from app.play.episode import EpisodeHistory
from app.play.instances import STALE_AFTER_S, instance_is_alive
from app.play.session import MAX_TICKS_BEHIND
from games import GameSpec


def _unknown(episode_id: str, why: str) -> protocol.ProtocolError:
    return protocol.ProtocolError(
        "unknown_episode", f"no episode {episode_id[:64]!r} of yours is waiting to be resumed{why}"
    )


class EpisodeStore:
    """Loads and claims the episodes of dead server processes for this one (`instance_id`)."""

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        instance_id: str,
        resume_timeout_s: float,
        stale_after_s: float = STALE_AFTER_S,
    ) -> None:
        self.session_factory = session_factory
        self.instance_id = instance_id
        self.resume_timeout_s = resume_timeout_s
        self.stale_after_s = stale_after_s

    def load(self, episode_id: str, participant_id: int, spec: GameSpec) -> EpisodeHistory:
        """The history of a resumable episode of `participant_id`, or a `ProtocolError`."""
        with self.session_factory() as session:
            episode = session.get(Episode, episode_id[:64])
            if (
                episode is None
                or episode.participant_id != participant_id
                or episode.source != EpisodeSource.HUMAN
            ):
                raise _unknown(episode_id, "")
            if episode.game != spec.name:
                raise protocol.ProtocolError(
                    "wrong_game",
                    f"episode {episode_id[:64]!r} is a game of {episode.game}, not of "
                    f"{spec.name}: resume it on /ws/play/{episode.game}",
                )
            self._check_owner(session, episode)
            if episode.game_version != spec.version or episode.seed is None:
                raise protocol.ProtocolError(
                    "not_replayable",
                    f"episode {episode_id[:64]!r} cannot be rebuilt here (no seed, or recorded "
                    f"under game version {episode.game_version}, this server runs {spec.version})",
                )
            rows = session.execute(
                select(
                    Step.index,
                    Step.action,
                    Step.reward,
                    Step.input_id,
                    Step.wall_time,
                    Step.terminated,
                    Step.truncated,
                )
                .where(Step.episode_id == episode.id)
                .order_by(Step.index)
            ).all()
            last_time = rows[-1].wall_time if rows else episode.started_at.timestamp()
            if time.time() - last_time > self.resume_timeout_s:
                raise _unknown(episode_id, f" (it waited over {self.resume_timeout_s:.0f} s)")
            if rows and (rows[-1].terminated or rows[-1].truncated):
                raise _unknown(episode_id, " (it is over)")
            if any(row.index != position for position, row in enumerate(rows)):
                raise protocol.ProtocolError(
                    "not_replayable", f"episode {episode_id[:64]!r} has a gap in its stored steps"
                )
            last_observation: Any = None
            if rows:
                stored = session.scalar(
                    select(Step.observation).where(
                        Step.episode_id == episode.id, Step.index == len(rows) - 1
                    )
                )
                dtype, shape = episode.observation_dtype, episode.observation_shape
                if stored is not None and dtype is not None and shape is not None:
                    last_observation = np.frombuffer(stored, dtype=dtype).reshape(shape)
            reconnects = session.scalar(
                select(func.count())
                .select_from(EpisodeEvent)
                .where(EpisodeEvent.episode_id == episode.id, EpisodeEvent.kind == "reconnect")
            )
            return EpisodeHistory(
                episode_id=episode.id,
                game=episode.game,
                seed=int(episode.seed),
                participant_id=participant_id,
                actions=[row.action for row in rows],
                rewards=[float(row.reward) for row in rows],
                last_observation=last_observation,
                last_input_id=int(rows[-1].input_id or 0) if rows else 0,
                first_seq=first_seq_after(
                    len(rows), time.time() - last_time, spec.fps, int(reconnects or 0)
                ),
                previous_instance=episode.server_instance,
                previous_status=EpisodeStatus(episode.status).value,
            )

    def _check_owner(self, session: Session, episode: Episode) -> None:
        """Refuse unless the episode is `running` with a dead owner or was `interrupted` by a
        sweep because its owner died."""
        status = EpisodeStatus(episode.status)
        if status == EpisodeStatus.RUNNING:
            if episode.server_instance == self.instance_id:  # ended here, its end not yet written
                raise _unknown(episode.id, "")
            if instance_is_alive(
                session, episode.server_instance, self.instance_id, self.stale_after_s
            ):
                raise _unknown(episode.id, " here: another server process holds it")
        elif not (
            status == EpisodeStatus.INTERRUPTED
            and (episode.flags or {}).get("ended_by") == "server_died"
        ):
            raise _unknown(episode.id, "")

    def claim(self, history: EpisodeHistory) -> bool:
        """Make this process the episode's owner, `running` again, if nobody changed it since
        `load` (compare-and-set on status and owner); False when another process was faster."""
        with self.session_factory() as session, session.begin():
            episode = session.get(Episode, history.episode_id)
            if episode is None:
                return False
            flags = {key: value for key, value in (episode.flags or {}).items()}
            flags.pop("ended_by", None)
            owner = Episode.server_instance
            same_owner = (
                owner.is_(None)
                if history.previous_instance is None
                else owner == history.previous_instance
            )
            claimed = updated_rows(
                session.execute(
                    update(Episode)
                    .where(
                        Episode.id == history.episode_id,
                        Episode.status == EpisodeStatus(history.previous_status),
                        same_owner,
                    )
                    .values(
                        status=EpisodeStatus.RUNNING,
                        server_instance=self.instance_id,
                        ended_at=None,
                        steps=len(history.actions),
                        flags=flags,
                    )
                    .execution_options(synchronize_session=False)
                )
            )
            return claimed == 1


def first_seq_after(stored_steps: int, elapsed_s: float, fps: int, reconnects: int) -> int:
    """A frame seq above any the dead process can have sent: it sent at most one frame per step
    (the stored ones and those it took in the `elapsed_s` since the last stored one, at `fps`
    and at most `MAX_TICKS_BEHIND` late) and one more per start and resume; one second more
    covers resumes whose events were not stored yet."""
    unstored_steps = math.ceil(max(elapsed_s, 0.0) * fps) + MAX_TICKS_BEHIND + 1
    return stored_steps + unstored_steps + reconnects + 1 + fps

"""Clips: a seeded window of a recorded episode, replayed through the game's renderer, as H.264.

Every clip of a study is made the same way, whoever played the episode:

1. **A recorded episode.** People's episodes as they were recorded; bots and trained policies
   are first recorded into the episodes table by the same session code (`record_demos`). Only
   the recording is read: its seed and its actions (`load_episode`).
2. **Replayed.** The game's play env (`GameSpec.make_play_env`, `render_mode="rgb_array"`) is
   reset with the episode's seed and steps the recorded actions (`replay`). The games are
   deterministic from seed and actions (Gopher's sticky actions included: ALE reseeds its RNG
   from the seed `reset` is given), and the replay checks every observation against the
   recorded one: a replay that drifts is refused (`ClipError`), so a clip never shows another
   game than the one recorded.
3. **A window.** `window_steps = round(clip_seconds * game fps)` consecutive states of the
   episode, the first drawn uniformly from `[0, steps - window_steps]` with `numpy`'s
   generator on `seed` (`choose_window`). An episode of fewer steps than the window is refused.
4. **Frames.** The game's own frame of each state, scaled without distortion to fit the clip's
   `width` x `height` and letterboxed in black (`fit_frame`), at the clip's `fps` (state
   `start + floor(k * game fps / fps)` for frame k, so a clip has `round(clip_seconds * fps)`
   frames whatever the episode). No score or time is drawn unless `hud=True`, and then the
   same way for every source (`draw_hud`).
5. **Encoded** (`encode_mp4`) with PyAV's libx264: preset veryfast, CRF 23, yuv420p, one
   thread (the same bytes for the same frames on any machine), MP4 with `+faststart` (the index
   first, so playback starts before the download ends), no audio, the container written
   `+bitexact` (no encoder tag, no creation time, no title) and x264's SEI (its version and
   settings string) dropped by the `filter_units=remove_types=6` bitstream filter.

`render_clip(episode, path, ...)` does 2-5 for one loaded episode; `new_clip_path` names a clip
file in the artifact store by a fresh random token (`artifacts/clips/{token}.mp4`).
"""

from __future__ import annotations

import math
import os
import secrets
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from sqlalchemy.orm import Session

from agents import demonstrations
from app.demos import load_demo
from app.models import Episode
from games import GAMES, GameSpec

CLIPS_DIR = "clips"
"""The clips' folder in the artifact store."""

STUDY_CLIP_SECONDS: dict[str, float] = {"apple": 15.0, "gopher": 15.0, "racer": 30.0}
"""The paper's clip lengths."""

DEFAULT_SIZES: dict[str, tuple[int, int]] = {
    "apple": (256, 256),
    "gopher": (320, 420),
    "racer": (320, 240),
}
"""(width, height) of a game's clips when a study names none: its frame (Gopher's 160x210
doubled), even on both sides as yuv420p needs."""

CRF = 23
PRESET = "veryfast"
HUD_UPDATES_PER_SECOND = 4
"""As on the play page: the score shown changes at most this often."""


class ClipError(ValueError):
    """A clip cannot be made as asked (an episode too short, without seed, or that replays
    differently from its recording; bad dimensions)."""


class RenderedClip(NamedTuple):
    path: Path
    frames: int
    window_start: int
    """The episode step (state index) the clip starts at."""


@dataclass(frozen=True)
class ClipFormat:
    """One study's clip format: every clip of a study has the same one."""

    clip_seconds: float
    width: int
    height: int
    fps: int
    hud: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.clip_seconds) and self.clip_seconds > 0):
            raise ClipError(f"clip_seconds must be positive, got {self.clip_seconds!r}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if value < 16 or value > 4096 or value % 2:
                raise ClipError(f"{name} must be even and in [16, 4096], got {value}")
        if not 1 <= self.fps <= 240:
            raise ClipError(f"fps must be in [1, 240], got {self.fps}")

    @property
    def frames(self) -> int:
        return max(1, round(self.clip_seconds * self.fps))

    def window_steps(self, spec: GameSpec) -> int:
        """How many consecutive states of an episode of the game the clip shows."""
        return max(1, round(self.clip_seconds * spec.fps))


def default_format(
    game: str,
    *,
    clip_seconds: float | None = None,
    width: int | None = None,
    height: int | None = None,
    fps: int | None = None,
    hud: bool = False,
) -> ClipFormat:
    """A game's clip format, with the paper's length, `DEFAULT_SIZES` and the game's own tick
    rate for whatever is not given."""
    spec = _spec(game)
    default_width, default_height = DEFAULT_SIZES.get(game, (320, 240))
    return ClipFormat(
        clip_seconds=clip_seconds if clip_seconds is not None else STUDY_CLIP_SECONDS[game],
        width=width if width is not None else default_width,
        height=height if height is not None else default_height,
        fps=fps if fps is not None else spec.fps,
        hud=hud,
    )


def _spec(game: str) -> GameSpec:
    if game not in GAMES:
        raise ClipError(f"unknown game {game!r}; known: {sorted(GAMES)}")
    return GAMES[game]


# -- the recorded episode -----------------------------------------------------------------------


def load_episode(session: Session, episode_id: str) -> demonstrations.Episode:
    """A recorded episode (`app.demos.load_demo`), or `ClipError` saying why it cannot be."""
    row = session.get(Episode, episode_id)
    if row is None:
        raise ClipError(f"no recorded episode {episode_id!r}")
    loaded = load_demo(session, row)
    if loaded is None:
        raise ClipError(f"episode {episode_id} has no recorded steps")
    return loaded


# -- replay -------------------------------------------------------------------------------------


@dataclass
class ReplayState:
    """The env in one state of the replayed episode (state i: after i actions)."""

    index: int
    observation: Any
    rewards: list[float]
    """The rewards of the steps so far (i of them)."""
    infos: list[dict[str, Any]]
    """The info entries the game's score reads, per step so far."""
    render: Callable[[], np.ndarray]
    """The game's frame of this state (only valid until the replay moves on)."""


def replay(
    episode: demonstrations.Episode, *, until: int | None = None, verify: bool = True
) -> Iterator[ReplayState]:
    """The episode's states 0 … `until` - 1 (default: all N + 1), replayed from its seed and
    actions in the game's play env. With `verify`, each observation is compared with the
    recorded one and a difference raises `ClipError` naming the step."""
    spec = _spec(episode.game)
    if episode.seed is None:
        raise ClipError(f"episode {episode.id} has no seed: it cannot be replayed")
    steps = len(episode.actions)
    stop = steps + 1 if until is None else min(until, steps + 1)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    env = spec.make_play_env()
    try:
        observation, _ = env.reset(seed=int(episode.seed))
        rewards: list[float] = []
        infos: list[dict[str, Any]] = []

        def render() -> np.ndarray:
            frame = env.render()
            if not isinstance(frame, np.ndarray):
                raise ClipError(f"{spec.env_id} render() gave no RGB array")
            return frame

        for index in range(stop):
            if verify and not _same(observation, episode.observations[index]):
                raise ClipError(
                    f"episode {episode.id} replays differently from its recording at state "
                    f"{index} (seed {episode.seed}); it cannot be rendered"
                )
            yield ReplayState(index, observation, rewards, infos, render)
            if index == stop - 1:
                break
            observation, reward, _, _, info = env.step(episode.actions[index])
            rewards.append(float(reward))
            infos.append({key: info[key] for key in spec.info_keys if key in info})
    finally:
        env.close()


def _same(observation: Any, recorded: np.ndarray) -> bool:
    current = np.asarray(observation)
    return current.shape == recorded.shape and np.array_equal(
        current.astype(recorded.dtype, copy=False), recorded
    )


# -- window and frames --------------------------------------------------------------------------


def choose_window(steps: int, window_steps: int, seed: int, episode_id: str = "") -> int:
    """The first state of a window of `window_steps` states in an episode of `steps` steps,
    drawn uniformly from [0, steps - window_steps] by `numpy.random.default_rng(seed)`."""
    if steps < window_steps:
        name = f"episode {episode_id}" if episode_id else "the episode"
        raise ClipError(
            f"{name} has {steps} steps, fewer than the clip's {window_steps}; "
            "its source needs a longer episode"
        )
    return int(np.random.default_rng(seed).integers(0, steps - window_steps + 1))


@dataclass(frozen=True)
class _Placement:
    width: int
    height: int
    left: int
    top: int
    interpolation: int


def _placement(frame_width: int, frame_height: int, width: int, height: int) -> _Placement:
    scale = min(width / frame_width, height / frame_height)
    scaled_width = min(width, max(1, round(frame_width * scale)))
    scaled_height = min(height, max(1, round(frame_height * scale)))
    if scale >= 1 and float(scale).is_integer():
        interpolation = cv2.INTER_NEAREST
    elif scale < 1:
        interpolation = cv2.INTER_AREA
    else:
        interpolation = cv2.INTER_LINEAR
    return _Placement(
        scaled_width,
        scaled_height,
        (width - scaled_width) // 2,
        (height - scaled_height) // 2,
        interpolation,
    )


def fit_frame(frame: np.ndarray, width: int, height: int) -> np.ndarray:
    """`frame` (H, W, 3) scaled by one factor on both axes to fit `width` x `height`, centred
    on black (letterboxed or pillarboxed): never stretched."""
    frame_height, frame_width = frame.shape[:2]
    place = _placement(frame_width, frame_height, width, height)
    canvas = np.zeros((height, width, 3), dtype=np.uint8)
    if (place.width, place.height) == (frame_width, frame_height):
        scaled = frame
    else:
        scaled = cv2.resize(
            np.ascontiguousarray(frame),
            (place.width, place.height),
            interpolation=place.interpolation,
        )
    canvas[place.top : place.top + place.height, place.left : place.left + place.width] = scaled
    return canvas


def draw_hud(frame: np.ndarray, score: float, time_left: float) -> np.ndarray:
    """The play page's HUD (score, time left) drawn over the frame's top-left corner, the same
    for every source."""
    height = frame.shape[0]
    scale = max(0.35, height / 640)
    thickness = max(1, round(scale * 2))
    seconds = max(0, math.ceil(time_left - 1e-9))
    shown = f"{score:.0f}" if float(score).is_integer() else f"{score:.1f}"
    text = f"Score {shown}  Time {seconds // 60}:{seconds % 60:02d}"
    (text_width, text_height), baseline = cv2.getTextSize(
        text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness
    )
    pad = max(2, round(4 * scale))
    cv2.rectangle(
        frame, (0, 0), (text_width + 2 * pad, text_height + baseline + 2 * pad), (0, 0, 0), -1
    )
    cv2.putText(
        frame,
        text,
        (pad, pad + text_height),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        (255, 255, 255),
        thickness,
        cv2.LINE_AA,
    )
    return frame


def clip_frames(
    episode: demonstrations.Episode, clip: ClipFormat, window_start: int, *, verify: bool = True
) -> Iterator[np.ndarray]:
    """The clip's `clip.frames` frames (height, width, 3) uint8, from state `window_start`."""
    spec = _spec(episode.game)
    window = clip.window_steps(spec)
    shown = [window_start + (k * spec.fps) // clip.fps for k in range(clip.frames)]
    shown = [min(index, window_start + window - 1) for index in shown]
    wanted: dict[int, int] = {}
    for index in shown:
        wanted[index] = wanted.get(index, 0) + 1
    max_steps = round(spec.fps * spec.duration_s)
    hud_every = max(1, spec.fps // HUD_UPDATES_PER_SECOND)
    score = 0.0
    for state in replay(episode, until=shown[-1] + 1, verify=verify):
        if clip.hud and (state.index % hud_every == 0 or state.index == window_start):
            score = float(spec.score(state.rewards, state.infos))
        repeats = wanted.get(state.index, 0)
        if not repeats:
            continue
        frame = fit_frame(state.render(), clip.width, clip.height)
        if clip.hud:
            draw_hud(frame, score, (max_steps - state.index) / spec.fps)
        for _ in range(repeats):
            yield frame


# -- encoding -----------------------------------------------------------------------------------


def encode_mp4(frames: Iterable[np.ndarray], path: Path, width: int, height: int, fps: int) -> int:
    """Write `frames` (RGB, height x width) as an H.264 MP4 at `path`; the number written.

    libx264 veryfast CRF 23, yuv420p, one thread, `+faststart`, no audio, no container tags
    (`+bitexact`) and no x264 SEI. Written to a temporary name beside `path` and renamed."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    written = 0
    try:
        container = av.open(
            str(partial),
            "w",
            format="mp4",
            container_options={"movflags": "+faststart", "fflags": "+bitexact"},
        )
        try:
            stream = container.add_stream("libx264", rate=fps)
            stream.width = width
            stream.height = height
            stream.pix_fmt = "yuv420p"
            stream.codec_context.thread_count = 1
            stream.options = {"preset": PRESET, "crf": str(CRF)}
            no_sei = av.bitstream.BitStreamFilterContext("filter_units=remove_types=6", stream)

            def mux(packets: Iterable[Any]) -> None:
                for packet in packets:
                    for filtered in no_sei.filter(packet):
                        filtered.stream = stream
                        container.mux(filtered)

            for frame in frames:
                if frame.shape != (height, width, 3):
                    raise ClipError(f"frame of shape {frame.shape}, expected {(height, width, 3)}")
                video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), "rgb24")
                video_frame.pts = written
                mux(stream.encode(video_frame))
                written += 1
            mux(stream.encode(None))
            for filtered in no_sei.filter(None):
                filtered.stream = stream
                container.mux(filtered)
        finally:
            container.close()
        if written == 0:
            raise ClipError("a clip needs at least one frame")
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    return written


# -- one clip -----------------------------------------------------------------------------------


def new_clip_name() -> tuple[str, str]:
    """A fresh random token (`secrets.token_urlsafe`, derived from nothing) and the artifact it
    names: `clips/{token}.mp4`."""
    token = secrets.token_urlsafe(24)
    return token, f"{CLIPS_DIR}/{token}.mp4"


def render_clip(
    episode: demonstrations.Episode,
    path: Path,
    *,
    clip_seconds: float,
    width: int,
    height: int,
    fps: int | None = None,
    hud: bool = False,
    seed: int = 0,
    verify: bool = True,
) -> RenderedClip:
    """One clip of `episode` (`load_episode(session, id)` or any recorded
    `agents.demonstrations.Episode`) at `path`: the window drawn by `seed`, replayed, fitted to
    `width` x `height`, at `fps` (default: the game's), HUD only if `hud`. Returns the path,
    the frame count (`round(clip_seconds * fps)`) and the window's first state.

    `ClipError` for an episode shorter than the window, without seed, or whose replay differs
    from its recording (with `verify`)."""
    spec = _spec(episode.game)
    clip = ClipFormat(clip_seconds, width, height, fps if fps is not None else spec.fps, hud)
    start = choose_window(len(episode.actions), clip.window_steps(spec), seed, episode.id)
    frames = clip_frames(episode, clip, start, verify=verify)
    written = encode_mp4(frames, path, clip.width, clip.height, clip.fps)
    return RenderedClip(path, written, start)

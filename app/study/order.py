"""A participant's items: the seeded and balanced order of a study's clips.

`build_order(study, clips, number, seed)`: one participant's items. Every judged source gets
the same number of items (`items_per_source`, default all its clips); which of a source's clips
a participant sees rotates with the participant's number, so clips are used evenly. The items
are laid out in blocks holding one item of each source, each block shuffled, so every source is
spread evenly over the positions; attention checks are put at random places after the first
item, drawn so that a check clip is in as many assignments as a judged clip (`check_draw`).
In a paired study an item is a machine clip beside a human clip, the side drawn at random.
Everything is drawn from `random.Random(seed)`, and the seed and the order are stored.
"""

from __future__ import annotations

import hashlib
import random
import secrets
from collections.abc import Sequence
from typing import Any

from app.models import Clip, EpisodeSource, Study, StudySource
from app.study.planning import check_pool


def new_opaque() -> str:
    """An opaque random token: 128 random bits, URL-safe, unrelated to any id."""
    return secrets.token_urlsafe(16)


def participant_seed(study_seed: int, number: int) -> int:
    digest = hashlib.sha256(f"humanlike-study:{study_seed}:{number}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFFFFFF


def _rotated(clips: Sequence[Clip], count: int, start: int) -> list[Clip]:
    if not clips:
        return []
    return [clips[(start + offset) % len(clips)] for offset in range(min(count, len(clips)))]


def check_draw(study: Study, per_source: int) -> tuple[int, int]:
    """How each attention-check source is drawn: `count` items for every participant, rotated
    over a pool of the source's first `pool` clips, with count / pool the share of a judged
    source's clips each participant sees (items_per_source / clips_per_source, in lowest
    terms). So every check clip shown is in as many assignments as every judged clip (were it
    in fewer, participants comparing their studies would spot it), with as few check items as
    that allows: one clip, the same for everyone, when everyone sees every clip
    (`app.study.planning.check_pool`, which the sample-size plan counts with too)."""
    return check_pool(per_source, study.clips_per_source)


def build_order(
    study: Study, clips: dict[int, list[Clip]], number: int, seed: int
) -> list[dict[str, Any]]:
    """The items of participant `number` (0-based) of `study`, drawn from `seed`."""
    rng = random.Random(seed)
    per_source = int((study.config or {}).get("items_per_source") or study.clips_per_source)
    judged = [source for source in study.sources if source.attention_answer is None]
    checks = [source for source in study.sources if source.attention_answer is not None]
    paired = study.design == "paired"

    def chosen(source: StudySource, count: int) -> list[Clip]:
        picked = _rotated(clips.get(source.id, []), count, number * count)
        rng.shuffle(picked)
        return picked

    humans: list[Clip] = []
    if paired:
        for source in judged:
            if source.source == EpisodeSource.HUMAN:
                humans.extend(clips.get(source.id, []))
        humans.sort(key=lambda clip: clip.id)
    human_turn = [number * per_source]

    def item(clip: Clip, check: str | None) -> dict[str, Any]:
        if not paired:
            return {"item": new_opaque(), "clips": [clip.id], "check": check}
        partner = humans[human_turn[0] % len(humans)]
        human_turn[0] += 1
        # An attention item in a paired study: the right answer is the human clip's side.
        if rng.random() < 0.5:
            return {"item": new_opaque(), "clips": [partner.id, clip.id], "check": check and "left"}
        return {"item": new_opaque(), "clips": [clip.id, partner.id], "check": check and "right"}

    lanes = []
    for source in judged:
        if paired and source.source == EpisodeSource.HUMAN:
            continue
        lanes.append([item(clip, None) for clip in chosen(source, per_source)])
    blocks = max((len(lane) for lane in lanes), default=0)
    order: list[dict[str, Any]] = []
    for index in range(blocks):
        block = [lane[index] for lane in lanes if index < len(lane)]
        rng.shuffle(block)
        order.extend(block)
    count, pool = check_draw(study, per_source)
    for source in checks:
        for clip in _rotated(clips.get(source.id, [])[:pool], count, number * count):
            check_item = item(clip, source.attention_answer)
            position = rng.randint(1, len(order)) if order else 0
            order.insert(position, check_item)
    return order

"""The clips, served by their opaque token: `GET /clips/{token}.mp4` (and `HEAD`).

Who may fetch a clip: staff (any logged-in experimenter or admin) always; a participant only when
a registered access check says the clip is theirs (`register_clip_access`: the studies code
supplies the assignment lookup). Everyone else gets the same 404 whether or not the token
exists, so a token cannot be probed: by the answer nor by its time (the access checks run for
a token that matches no clip too).

The bytes come from the artifact store (`app.artifacts`) through this host's local copy
(`local_path`, found by the clip's SHA-256 without asking the database once cached). Behind the
nginx that `humanlike run --web-processes N` starts (`HUMANLIKE_ACCEL_REDIRECT`), the route
only decides who may fetch the clip and answers with `X-Accel-Redirect` to the proxy's internal
location (`app.web.proxy.ACCEL_LOCATION`): nginx sends the file itself (sendfile), ranges and
`HEAD` included. Otherwise the route streams the bytes itself, as below.

Nothing in the response hints at the source: no `Content-Disposition` file name, no ids; the
`ETag` is a prefix of the SHA-256 of the file's bytes (`clips.sha256`), `Cache-Control` is
`private` (no shared cache keeps it). Through nginx the headers are nginx's for a static file
whose modification time is the same fixed one for every clip
(`app.artifacts.store.FIXED_MTIME`): its `Last-Modified` and `ETag` tell clips apart by their
size only, as `Content-Length` does.

Byte ranges as browsers' video elements use them (the route's own; nginx's alike): one range
`bytes=a-b`, `bytes=a-` or the suffix `bytes=-n` is answered 206 with `Content-Range`; a range
that starts past the end (or an empty suffix) is 416 with `Content-Range: bytes */size`; a
malformed or multi-range header is ignored (200, the whole file), as RFC 9110 allows, and so is
a `Range` whose `If-Range` does not match the ETag.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import Response, StreamingResponse
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.artifacts import ArtifactError, artifact_store
from app.models import Clip
from app.settings import Settings
from app.web.deps import PUBLIC, get_settings_dep, optional_user
from app.web.errors import ApiError
from app.web.proxy import ACCEL_LOCATION

router = APIRouter(dependencies=[PUBLIC])

ClipAccessCheck = Callable[[Request, Session, Clip], bool]
"""Whether the participant making the request may fetch `clip` (their assignment holds it)."""

_ACCESS_CHECKS: list[ClipAccessCheck] = []

CHUNK_BYTES = 256 * 1024
"""The route's reads; a clip (or range) of at most this many bytes is sent in one piece."""
CACHE_CONTROL = "private, max-age=3600"
TOKEN_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
_RANGE = re.compile(r"bytes=(\d*)-(\d*)")


def register_clip_access(check: ClipAccessCheck) -> ClipAccessCheck:
    """Add a participant access check (usable as a decorator); a clip is served to a
    participant when any registered check says yes."""
    if check not in _ACCESS_CHECKS:
        _ACCESS_CHECKS.append(check)
    return check


def unregister_clip_access(check: ClipAccessCheck) -> None:
    if check in _ACCESS_CHECKS:
        _ACCESS_CHECKS.remove(check)


def _not_found() -> ApiError:
    return ApiError(404, "not_found", "no such clip")


def parse_range(header: str | None, size: int) -> tuple[int, int] | None | str:
    """The inclusive byte range a `Range` header asks of a file of `size` bytes: (first, last);
    None to serve the whole file (no header, or one to ignore); "unsatisfiable" for a 416."""
    if header is None:
        return None
    match = _RANGE.fullmatch(header.strip())
    if match is None:
        return None
    first_text, last_text = match.groups()
    if not first_text:
        if not last_text:
            return None
        suffix = int(last_text)
        if suffix == 0 or size == 0:
            return "unsatisfiable"
        return max(0, size - suffix), size - 1
    first = int(first_text)
    last = int(last_text) if last_text else size - 1
    if last_text and last < first:
        return None
    if first >= size:
        return "unsatisfiable"
    return first, min(last, size - 1)


def _read(path: Path, first: int, length: int) -> Iterator[bytes]:
    with path.open("rb") as file:
        file.seek(first)
        left = length
        while left > 0:
            block = file.read(min(CHUNK_BYTES, left))
            if not block:
                return
            left -= len(block)
            yield block


@router.api_route("/clips/{token}.mp4", methods=["GET", "HEAD"])
async def get_clip(token: str, request: Request) -> Response:
    """The clip route, in one hop to a worker thread: the session, the login check and the
    answer together. (As sync dependencies each would take its own hop there and back, and
    under load those hand-offs were most of a small clip's server time.)"""
    return await run_in_threadpool(_answer_clip, token, request)


def _answer_clip(token: str, request: Request) -> Response:
    settings = get_settings_dep(request)
    with request.app.state.session_factory() as session:
        staff = optional_user(request, session) is not None
        return serve_clip(token, request, session, settings, staff)


def serve_clip(
    token: str, request: Request, session: Session, settings: Settings, staff: bool
) -> Response:
    """The clip route's whole answer: who may fetch the clip, and which bytes. (Kept apart from
    the decorated route so that mutation testing, which skips decorated functions, reaches it.)"""
    if TOKEN_PATTERN.fullmatch(token) is None:
        raise _not_found()
    clip = session.scalar(select(Clip).where(Clip.token == token))
    # The access checks run for a token that matches no clip too, on a clip of no study that
    # nobody holds: a refusal does the same work either way, and its time tells nothing.
    checked = clip if clip is not None else Clip(id=0, study_id=0, token=token, path="")
    allowed = staff or any(check(request, session, checked) for check in _ACCESS_CHECKS)
    if clip is None or not allowed:
        raise _not_found()
    store = artifact_store(settings, session)
    try:
        path = store.local_path(clip.path, sha256=clip.sha256)
    except ArtifactError:
        raise _not_found() from None
    if settings.accel_redirect:
        session.close()
        internal = ACCEL_LOCATION + path.relative_to(store.served_root).as_posix()
        headers = {"Cache-Control": CACHE_CONTROL, "X-Accel-Redirect": internal}
        return Response(status_code=200, headers=headers, media_type="video/mp4")
    size = path.stat().st_size
    headers = {"Accept-Ranges": "bytes", "Cache-Control": CACHE_CONTROL}
    if clip.sha256:
        headers["ETag"] = f'"{clip.sha256[:32]}"'
    wanted = parse_range(request.headers.get("range"), size)
    if_range = request.headers.get("if-range")
    if wanted is not None and if_range is not None and if_range != headers.get("ETag"):
        wanted = None
    if wanted == "unsatisfiable":
        return Response(status_code=416, headers={**headers, "Content-Range": f"bytes */{size}"})
    if wanted is None:
        first, last, status = 0, size - 1, 200
    else:
        assert isinstance(wanted, tuple)
        first, last = wanted
        status = 206
        headers["Content-Range"] = f"bytes {first}-{last}/{size}"
    length = last - first + 1 if size else 0
    headers["Content-Length"] = str(length)
    # The request's session would otherwise stay checked out of the pool until the last byte
    # is sent: with many participants loading clips at once the pool runs dry.
    session.close()
    if request.method == "HEAD":
        return Response(status_code=status, headers=headers, media_type="video/mp4")
    if length <= CHUNK_BYTES:
        # One read here, on the request's thread: streaming it would cost a hop to a thread and
        # back per chunk, which under load is most of a small clip's server time.
        body = b"".join(_read(path, first, length))
        return Response(body, status_code=status, headers=headers, media_type="video/mp4")
    return StreamingResponse(
        _read(path, first, length), status_code=status, headers=headers, media_type="video/mp4"
    )

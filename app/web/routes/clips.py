"""The clips, served by their opaque token: `GET /clips/{token}.mp4` (and `HEAD`).

Who may fetch a clip: staff (any logged-in experimenter or admin) always; a participant the
clips their assignments hold in studies that are open (`app.web.routes.study.caller_clips`, of
`app.study.assignments.participant_clips`). Everyone else gets the same 404 whether or not the
token exists, so a token cannot be probed: by the answer nor by its time (what a refusal reads
depends on the caller alone, never on the token asked for).

A participant's clips are answered by `ClipRoute`, an ASGI layer in front of the application
(`app.web.main.HumanLikeApp`), without the router, the session middleware or a hop to a worker
thread once the answer is known (`ClipAccess`, one per web process):

- **who may fetch what**: the caller's clips, read once (two queries, a third for a bearer
  token) and kept `GRANT_TTL_S` seconds by who the caller is (the cookie's participant id, or
  the hash of the bearer token; at most `MAX_CALLERS` of them, the least recently asked for
  going first). Within those seconds a study that closes or a token that a resume on another
  device ends is still served its clips; a clip the assignments do not hold never is. A caller
  whose clips are not known yet waits for the read, whichever token they ask for.
- **the bytes**: this host's copy (`local_path`, found by the clip's SHA-256 without asking the
  database once cached), its length, and for a clip of at most `CHUNK_BYTES` the bytes
  themselves, kept in memory (at most `MEMORY_BYTES` together) by the artifact's name and
  SHA-256, so never stale;
  a path handed to nginx is checked again (and its cached copy's use stamped, so the read
  cache keeps it) every `RECHECK_S`.

Staff, a browser page asking for HTML (whose 404 is a page), and any failure on the way (the
database down: its 503) go through the ordinary route (`get_clip`, `serve_clip`), which makes
the same decision from the database on each request.

Behind the nginx that `humanlike run --web-processes N` starts (`HUMANLIKE_ACCEL_REDIRECT`), the
route only decides who may fetch the clip and answers with `X-Accel-Redirect` to the proxy's
internal location (`app.web.proxy.ACCEL_LOCATION`): nginx sends the file itself (sendfile),
ranges and `HEAD` included. Otherwise the route sends the bytes itself, as below.

Nothing in the response hints at the source: no `Content-Disposition` file name, no ids; the
`ETag` is a prefix of the SHA-256 of the file's bytes (`clips.sha256`), `Cache-Control` is
`private` (no shared cache keeps it), `Vary: Cookie` (the answer depends on who asks). Through
nginx the headers are nginx's for a static file whose modification time is the same fixed one
for every clip (`app.artifacts.store.FIXED_MTIME`): its `Last-Modified` and `ETag` tell clips
apart by their size only, as `Content-Length` does.

Byte ranges as browsers' video elements use them (the route's own; nginx's alike): one range
`bytes=a-b`, `bytes=a-` or the suffix `bytes=-n` is answered 206 with `Content-Range`; a range
that starts past the end (or an empty suffix) is 416 with `Content-Range: bytes */size`; a
malformed or multi-range header is ignored (200, the whole file), as RFC 9110 allows, and so is
a `Range` whose `If-Range` does not match the ETag.
"""

from __future__ import annotations

import json
import re
import time
from base64 import b64decode
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import itsdangerous
from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import Response, StreamingResponse
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.artifacts import ArtifactError, artifact_store
from app.models import Clip
from app.settings import Settings
from app.study.assignments import ClipFile
from app.web.deps import PUBLIC, get_settings_dep, optional_user
from app.web.errors import ApiError, error_body
from app.web.proxy import ACCEL_LOCATION
from app.web.routes.study import caller_clips, clip_caller_key

router = APIRouter(dependencies=[PUBLIC])

CHUNK_BYTES = 256 * 1024
"""The route's reads; a clip (or range) of at most this many bytes is sent in one piece."""
CACHE_CONTROL = "private, max-age=3600"
TOKEN_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
_RANGE = re.compile(r"bytes=(\d*)-(\d*)")
_CLIP_PATH = re.compile(r"/clips/([^/]+)\.mp4")

GRANT_TTL_S = 5.0
"""How long a caller's clips are kept: what a closed study or an ended token is served late by."""
MAX_CALLERS = 2048
MEMORY_BYTES = 32 * 1024 * 1024
MAX_COPIES = 4096
RECHECK_S = 10.0
"""How often a copy handed to nginx by its path is looked up again (well within the read
cache's `RECENT_S`, so a copy in use is never evicted)."""

NOT_FOUND_BODY = json.dumps(
    error_body("not_found", "no such clip"), ensure_ascii=False, separators=(",", ":")
).encode()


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


@dataclass(frozen=True, slots=True)
class LocalCopy:
    """A clip's bytes on this host: its file, length and ETag; the bytes themselves when small
    enough to keep; the proxy's internal address of it when nginx sends it."""

    path: Path
    size: int
    etag: str | None
    body: bytes | None = None
    internal: str | None = None


def local_copy(settings: Settings, bind: Any, file: ClipFile, keep_body: bool) -> LocalCopy:
    """The copy of `file` on this host (`ArtifactError` without one), read into memory when
    `keep_body` and it is small."""
    store = artifact_store(settings, bind)
    path = store.local_path(file.path, sha256=file.sha256)
    etag = f'"{file.sha256[:32]}"' if file.sha256 else None
    if settings.accel_redirect:
        internal = ACCEL_LOCATION + path.relative_to(store.served_root).as_posix()
        return LocalCopy(path, 0, etag, internal=internal)
    size = path.stat().st_size
    body = path.read_bytes() if keep_body and size <= CHUNK_BYTES else None
    if body is not None and len(body) != size:
        body = None  # replaced while read: sent from the file, as a large one is
    return LocalCopy(path, size, etag, body)


def copy_response(method: str, range_header: str | None, if_range: str | None,
                  copy: LocalCopy) -> Response:  # fmt: skip
    """The answer of a clip the caller may fetch: the headers for nginx to send `copy`, or
    the bytes (or the asked range of them) with their headers."""
    if copy.internal is not None:
        headers = {"Cache-Control": CACHE_CONTROL, "X-Accel-Redirect": copy.internal}
        return Response(status_code=200, headers=headers, media_type="video/mp4")
    size = copy.size
    headers = {"Accept-Ranges": "bytes", "Cache-Control": CACHE_CONTROL}
    if copy.etag is not None:
        headers["ETag"] = copy.etag
    wanted = parse_range(range_header, size)
    if wanted is not None and if_range is not None and if_range != copy.etag:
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
    if method == "HEAD":
        return Response(status_code=status, headers=headers, media_type="video/mp4")
    if copy.body is not None:
        body = copy.body if length == size else copy.body[first : first + length]
        return Response(body, status_code=status, headers=headers, media_type="video/mp4")
    if length <= CHUNK_BYTES:
        # One read here, on the request's thread: streaming it would cost a hop to a thread and
        # back per chunk, which under load is most of a small clip's server time.
        body = b"".join(_read(copy.path, first, length))
        return Response(body, status_code=status, headers=headers, media_type="video/mp4")
    return StreamingResponse(
        _read(copy.path, first, length), status_code=status, headers=headers,
        media_type="video/mp4",
    )  # fmt: skip


@router.api_route("/clips/{token}.mp4", methods=["GET", "HEAD"])
async def get_clip(token: str, request: Request) -> Response:
    """The clip route of staff (and of whatever `ClipRoute` leaves to it), in one hop to a
    worker thread: the session, the login check and the answer together. (As sync dependencies
    each would take its own hop there and back, and under load those hand-offs were most of a
    small clip's server time.)"""
    return await run_in_threadpool(_answer_clip, token, request)


def _answer_clip(token: str, request: Request) -> Response:
    settings = get_settings_dep(request)
    with request.app.state.session_factory() as session:
        staff = optional_user(request, session) is not None
        return serve_clip(token, request, session, settings, staff)


def serve_clip(
    token: str, request: Request, session: Session, settings: Settings, staff: bool
) -> Response:
    """The clip route's whole answer from the database: who may fetch the clip, and which
    bytes. (Kept apart from the decorated route so that mutation testing, which skips decorated
    functions, reaches it.) A participant's refusal reads their clips whichever token they ask
    for; staff may fetch any clip."""
    if TOKEN_PATTERN.fullmatch(token) is None:
        raise _not_found()
    if staff:
        row = session.execute(
            select(Clip.path, Clip.sha256).where(Clip.token == token)
        ).one_or_none()
        file = None if row is None else ClipFile(row.path, row.sha256)
    else:
        file = caller_clips(request, session).get(token)
    if file is None:
        raise _not_found()
    try:
        copy = local_copy(settings, session, file, keep_body=False)
    except ArtifactError:
        raise _not_found() from None
    # The request's session would otherwise stay checked out of the pool until the last byte
    # is sent: with many participants loading clips at once the pool runs dry.
    session.close()
    return copy_response(
        request.method, request.headers.get("range"), request.headers.get("if-range"), copy
    )


class ClipGrants:
    """Each caller's clips (`caller_clips`), by who the caller is (`clip_caller_key`), for
    `ttl_s` seconds; at most `max_callers`, the least recently asked for dropped first."""

    def __init__(
        self,
        ttl_s: float = GRANT_TTL_S,
        max_callers: int = MAX_CALLERS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.ttl_s = ttl_s
        self.max_callers = max_callers
        self.clock = clock
        self._entries: OrderedDict[Hashable, tuple[float, Mapping[str, ClipFile]]] = OrderedDict()

    def get(self, key: Hashable) -> Mapping[str, ClipFile] | None:
        """The caller's clips while kept, else None (read them again)."""
        entry = self._entries.get(key)
        if entry is None:
            return None
        if self.clock() >= entry[0]:
            del self._entries[key]
            return None
        self._entries.move_to_end(key)
        return entry[1]

    def put(self, key: Hashable, clips: Mapping[str, ClipFile]) -> None:
        self._entries[key] = (self.clock() + self.ttl_s, clips)
        self._entries.move_to_end(key)
        while len(self._entries) > self.max_callers:
            self._entries.popitem(last=False)

    def clear(self) -> None:
        self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)


class LocalCopies:
    """The clips' copies this process has found, by artifact name and SHA-256 (so never stale:
    a replaced artifact has another hash), at most `max_copies` and `max_bytes` of bytes kept;
    one without its bytes (nginx's, or a large one) is looked up again after `recheck_s`."""

    def __init__(
        self,
        max_copies: int = MAX_COPIES,
        max_bytes: int = MEMORY_BYTES,
        recheck_s: float = RECHECK_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_copies = max_copies
        self.max_bytes = max_bytes
        self.recheck_s = recheck_s
        self.clock = clock
        self.bytes_kept = 0
        self._copies: OrderedDict[Hashable, tuple[float, LocalCopy]] = OrderedDict()

    def get(self, key: Hashable) -> LocalCopy | None:
        entry = self._copies.get(key)
        if entry is None:
            return None
        found_at, copy = entry
        if copy.body is None and self.clock() - found_at >= self.recheck_s:
            self._drop(key)
            return None
        self._copies.move_to_end(key)
        return copy

    def put(self, key: Hashable, copy: LocalCopy) -> None:
        if copy.body is not None and len(copy.body) > self.max_bytes:
            copy = LocalCopy(copy.path, copy.size, copy.etag, None, copy.internal)
        self._drop(key)
        self._copies[key] = (self.clock(), copy)
        self.bytes_kept += len(copy.body or b"")
        while len(self._copies) > self.max_copies or self.bytes_kept > self.max_bytes:
            self._drop(next(iter(self._copies)))

    def _drop(self, key: Hashable) -> None:
        entry = self._copies.pop(key, None)
        if entry is not None:
            self.bytes_kept -= len(entry[1].body or b"")


class ClipAccess:
    """One web process's memory of who may fetch which clip and of the clips' bytes."""

    def __init__(self, grants: ClipGrants | None = None, copies: LocalCopies | None = None):
        self.grants = grants or ClipGrants()
        self.copies = copies or LocalCopies()


def read_session_cookie(signer: itsdangerous.TimestampSigner, value: str | None,
                        max_age: int) -> dict[str, Any]:  # fmt: skip
    """The session as `SessionMiddleware` reads it from its cookie: empty when absent, forged
    or expired."""
    if value is None:
        return {}
    try:
        data = json.loads(b64decode(signer.unsign(value.encode("utf-8"), max_age=max_age)))
    except (itsdangerous.BadSignature, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


class ClipRoute:
    """ASGI: `GET`/`HEAD /clips/{token}.mp4` of a participant or a stranger, answered from
    `ClipAccess` (module docstring) without the application behind it; everything else, and
    whatever this cannot answer (staff, an HTML page's 404, a failure), to `app`."""

    def __init__(self, app: ASGIApp, web_app: FastAPI, session_cookie: str) -> None:
        self.app = app
        self.web_app = web_app
        self.session_cookie = session_cookie
        settings: Settings = web_app.state.settings
        self.settings = settings
        self.signer = itsdangerous.TimestampSigner(settings.resolved_secret_key())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] in ("GET", "HEAD"):
            match = _CLIP_PATH.fullmatch(scope["path"])
            if match is not None:
                response = await self.answer(scope, match.group(1))
                if response is not None:
                    await response(scope, receive, _varying(send))
                    return
        await self.app(scope, receive, send)

    async def answer(self, scope: Scope, token: str) -> Response | None:
        """The answer to a participant's or a stranger's clip request; None to leave it to the
        application."""
        request = Request(scope)
        if "text/html" in request.headers.get("accept", ""):
            return None
        session = read_session_cookie(
            self.signer, request.cookies.get(self.session_cookie), self.settings.session_max_age_s
        )
        if "user_id" in session:
            return None  # staff (or a stale login): the application decides
        scope["session"] = session
        return await answer_participant(self.web_app, request, token)


async def answer_participant(web_app: FastAPI, request: Request, token: str) -> Response | None:
    """A participant's or a stranger's clip answer (`ClipRoute`), None on a failure for the
    application to answer. A stranger is refused at once; a participant's clips come from
    `ClipAccess.grants` or one read of them, the same read whichever token is asked for."""
    if TOKEN_PATTERN.fullmatch(token) is None:
        return not_found_response()
    key = clip_caller_key(request)
    if key is None:
        return not_found_response()
    access: ClipAccess = web_app.state.clip_access
    clips = access.grants.get(key)
    if clips is None:
        try:
            clips = await run_in_threadpool(_read_caller_clips, web_app, request)
        except Exception:  # the database's errors are the application's to answer
            return None
        access.grants.put(key, clips)
    file = clips.get(token)
    if file is None:
        return not_found_response()
    copy = access.copies.get(file) if file.sha256 else None
    if copy is None:
        settings: Settings = web_app.state.settings
        try:
            copy = await run_in_threadpool(local_copy, settings, web_app.state.engine, file, True)
        except ArtifactError:
            return not_found_response()
        except Exception:
            return None
        if file.sha256:
            access.copies.put(file, copy)
    return copy_response(
        request.method, request.headers.get("range"), request.headers.get("if-range"), copy
    )


def _read_caller_clips(web_app: FastAPI, request: Request) -> Mapping[str, ClipFile]:
    with web_app.state.session_factory() as session:
        return caller_clips(request, session)


def not_found_response() -> Response:
    """The clip route's 404, as the application's error handler writes it for an API client."""
    return Response(NOT_FOUND_BODY, status_code=404, media_type="application/json")


def _varying(send: Send) -> Send:
    """`send` adding `Vary: Cookie`, as the session middleware does to the application's clip
    answers (they read the session), so that both paths answer with the same headers."""

    async def varying(message: Message) -> None:
        if message["type"] == "http.response.start":
            message = {**message, "headers": [*message.get("headers", []), (b"vary", b"Cookie")]}
        await send(message)

    return varying

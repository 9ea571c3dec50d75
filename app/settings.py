"""Configuration of the whole service: one pydantic-settings class read from `HUMANLIKE_*`.

Every process (web service, worker, CLI) reads its configuration through `get_settings()`:

- `HUMANLIKE_DATA_DIR` (`./data`): the SQLite file, artifacts (policies, clips, exports).
- `HUMANLIKE_DATABASE_URL` (SQLite at `DATA_DIR/humanlike.db`): any SQLAlchemy URL, e.g.
  `postgresql+psycopg://user:pass@host:5432/humanlike`.
- `HUMANLIKE_SECRET_KEY` (generated once, kept in `DATA_DIR/secret_key`): signs session cookies,
  CSRF tokens and training checkpoints; set it when several web processes must accept each
  other's cookies, or workers not sharing `DATA_DIR` resume each other's checkpoints.
- `HUMANLIKE_HOST` (`127.0.0.1`), `HUMANLIKE_PORT` (`8000`): where the web service listens.
- `HUMANLIKE_ADMIN_EMAIL` (`admin@localhost`), `HUMANLIKE_ADMIN_PASSWORD` (unset: generated and
  printed once): the first admin account, created by `humanlike run` when there is none.
- `HUMANLIKE_DEVICE` (`auto`): torch device for training, `auto`, `cpu` or `cuda`; training code
  asks `Settings.torch_device()` for the device to use.
- `HUMANLIKE_CONSENT_TEXT`, `HUMANLIKE_CONSENT_VERSION` (`1`): the consent screen shown before
  play (and on the page of a study without a consent text of its own), and the version stored
  with each participant's consent.
- `HUMANLIKE_SESSION_MAX_AGE_S` (`43200`): lifetime of a login session;
  `HUMANLIKE_COOKIE_SECURE` (`false`): send the session cookie over HTTPS only. Off while
  `HUMANLIKE_HOST` is not a loopback address, every server start warns (`cookie_warning`).
- `HUMANLIKE_LOGIN_ATTEMPTS_PER_WINDOW` (`5`), `HUMANLIKE_LOGIN_WINDOW_S` (`300`): failed logins
  allowed per client address and e-mail within the window.
- `HUMANLIKE_WORKER_POLL_S` (`1`), `HUMANLIKE_WORKER_HEARTBEAT_S` (`5`),
  `HUMANLIKE_WORKER_STALE_S` (`60`): how often an idle worker looks for jobs, how often a busy one
  heartbeats, and after how long without a heartbeat a running job is requeued.
- `HUMANLIKE_ARTIFACT_STORE` (`auto`): where artifacts (policy files, checkpoints, exports,
  clips) live: `database` (in the database, so every host with its URL has them; the default
  on PostgreSQL) or `directory` (under `HUMANLIKE_ARTIFACTS_DIR`; the default on SQLite).
- `HUMANLIKE_ARTIFACTS_DIR` (`DATA_DIR/artifacts`): the directory store's folder (and what
  `humanlike artifacts migrate` reads from).
- `HUMANLIKE_ARTIFACT_CACHE_DIR` (`DATA_DIR/artifact-cache`), `HUMANLIKE_ARTIFACT_CACHE_BYTES`
  (2 GiB): this host's read cache of database artifacts and its bound (least recently used
  copies go first).
- `HUMANLIKE_ACCEL_REDIRECT` (`false`): hand clip bytes to the nginx in front with
  `X-Accel-Redirect` (`run`/`serve --web-processes N` set it for the web processes behind
  their own nginx).
- `HUMANLIKE_TORCH_THREADS` (`1`): torch's intra-op threads in a worker (`torch.set_num_threads`),
  so that several workers on one machine do not fight over its cores.
- `HUMANLIKE_CHECKPOINT_EVERY_S` (`300`): how often a long training job saves its checkpoint
  (a requeued job resumes from the last one).
- `HUMANLIKE_PLAY_RESUME_TIMEOUT_S` (`120`): how long a game whose socket dropped waits for its
  participant to reconnect and resume before it ends as `abandoned`.
- `HUMANLIKE_ALLOWED_ORIGINS` (empty): origins besides this site's own (comma-separated
  `scheme://host[:port]`, e.g. `https://study.example.org`) whose pages may open the play
  socket; a browser's handshake from any other `Origin` is refused (`app.web.middleware`).
- `HUMANLIKE_MAX_BODY_BYTES` (`65536`), `HUMANLIKE_MAX_JOB_BODY_BYTES` (`1048576`): the largest
  request body any route accepts, and the larger one of `POST /api/jobs` (a job's parameters and
  demo episode ids); beyond it 413 `payload_too_large` (`app.web.limits`).
- `HUMANLIKE_PARTICIPANTS_PER_WINDOW` (`30`), `HUMANLIKE_PARTICIPANTS_WINDOW_S` (`60`): new
  participants one client address may create within the window (then 429).
- `HUMANLIKE_JOINS_PER_WINDOW` (`30`), `HUMANLIKE_JOINS_WINDOW_S` (`60`): study joins
  (`POST /api/s/{slug}/join`, refused ones included) one client address may make within the
  window (then 429); a lab whose participants share one address may need more.
- `HUMANLIKE_LOGIN_FAILURES_PER_ADDRESS` (`20`): failed logins one client address may make
  within `HUMANLIKE_LOGIN_WINDOW_S`, whatever the e-mails (then 429).
- `HUMANLIKE_PASSWORD_HASH_CONCURRENCY` (`2`), `HUMANLIKE_PASSWORD_HASH_WAIT_S` (`3`): password
  hashes (argon2, 64 MiB each) the web process computes at once, and how long a login waits for
  a turn before it is answered 503 `server_busy`.
- `HUMANLIKE_TRUSTED_PROXIES` (empty): addresses or networks (comma-separated, e.g.
  `127.0.0.1,10.0.0.0/8`) of the reverse proxies whose `X-Forwarded-For` is believed; empty:
  nobody's, and the client address is the TCP peer's (throttles and logs alike).
- `HUMANLIKE_PLAY_GAMES_PER_PARTICIPANT` (`1`): games one participant may have running at once
  (then `already_playing`); `HUMANLIKE_PLAY_MAX_GAMES` (`24`): games of all participants at
  once (then `server_busy`); `HUMANLIKE_PLAY_MAX_PAUSED` (`100`): games whose socket dropped
  waiting for a resume (beyond it the longest waiting ends `abandoned`). A participant keeps at
  most one such game: a new `start` ends it. `HUMANLIKE_PLAY_GAMES_PER_ADDRESS` (`8`): games
  of participants of one client address at once (then `server_busy`);
  `HUMANLIKE_PLAY_PAUSED_PER_ADDRESS` (`10`): paused games of one address (beyond it, and
  beyond the global bound, that address's own longest waiting game ends first). On PostgreSQL
  the per-address throttles above and these two address caps count over every web process and
  host (`app.web.limits`, `app.play.places`); the other game caps and the password-hash slots
  are each web process's own.
- `HUMANLIKE_STUDY_OPEN_MAX_CLIPS` (`100`): the most clips opening one study may queue to record
  and render (`clips_per_source` × its sources); a larger study is refused (`too_many_clips`).
- `HUMANLIKE_STUDY_PLACE_EXPIRY_S` (`3600`): how long after their last answer a participant who
  has not finished keeps their place toward a study's `target_participants`; then the place is
  given back to newcomers (`app.study.assignments.places_taken`).
- `HUMANLIKE_HEADER_TIMEOUT_S` (`10`): a connection that has not sent a whole request head
  within this many seconds is closed (`app.web.server`).
- `HUMANLIKE_RECORDER_STALL_S` (`10`): a recorder whose writes have failed for this long is
  stalled: `/healthz` answers 503 and players are told (`recording_stalled`).
- `HUMANLIKE_WEB_PROCESSES` (`1`): web processes `humanlike run` and `serve` start (the
  `--web-processes` option wins); more than one run behind an nginx reverse proxy on
  `HUMANLIKE_HOST:HUMANLIKE_PORT` and need PostgreSQL (docs/scaling.md).
  `HUMANLIKE_PROXY_BINARY` (`nginx`): the nginx executable, a path or a name looked up on PATH
  and in /usr/sbin.

A malformed value stops start-up with `SettingsError`, whose message names the variable
(e.g. `HUMANLIKE_PORT: Input should be a valid integer`).
"""

from __future__ import annotations

import ipaddress
import secrets
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal
from urllib.parse import urlsplit

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ENV_PREFIX = "HUMANLIKE_"

DEFAULT_CONSENT_TEXT = (
    "You are invited to take part in a research study about game-playing agents. "
    "You will play a short game and may be asked to watch short clips and judge whether a "
    "human or a machine played them. We record your game inputs and the game frames; we do not "
    "record your name. Participation is voluntary and you may stop at any time."
)


DEFAULT_PORTS = {"http": 80, "https": 443}


def normalise_origin(origin: str) -> str:
    """`scheme://host[:port]`, lower case, the scheme's default port left out; ValueError for
    anything else (a path, a query, user info, a scheme other than http or https)."""
    parts = urlsplit(origin.strip())
    if (
        parts.scheme.lower() not in ("http", "https")
        or not parts.hostname
        or parts.path not in ("", "/")
        or parts.query
        or parts.fragment
        or parts.username is not None
    ):
        raise ValueError(f"not an origin (scheme://host[:port]): {origin!r}")
    scheme = parts.scheme.lower()
    port = parts.port  # ValueError for a port that is not a number
    host = parts.hostname.lower()
    if ":" in host:
        host = f"[{host}]"
    if port is None or port == DEFAULT_PORTS[scheme]:
        return f"{scheme}://{host}"
    return f"{scheme}://{host}:{port}"


class SettingsError(RuntimeError):
    """A `HUMANLIKE_*` variable holds a value the service cannot use."""


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore")

    data_dir: Path = Path("./data")
    database_url: str = ""
    """Empty means SQLite at `data_dir/humanlike.db`."""
    secret_key: str = ""
    """Empty means a random key generated once and kept in `data_dir/secret_key`."""
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    admin_email: str = "admin@localhost"
    admin_password: str | None = None
    device: Literal["auto", "cpu", "cuda"] = "auto"
    consent_text: str = DEFAULT_CONSENT_TEXT
    consent_version: str = "1"
    cookie_secure: bool = False
    """Send the session cookie over HTTPS only; turn on behind a TLS-terminating proxy."""
    session_max_age_s: int = Field(default=12 * 3600, gt=0)
    login_attempts_per_window: int = Field(default=5, gt=0)
    login_window_s: int = Field(default=300, gt=0)
    worker_heartbeat_s: float = Field(default=5.0, gt=0)
    worker_stale_s: float = Field(default=60.0, gt=0)
    worker_poll_s: float = Field(default=1.0, gt=0)
    play_resume_timeout_s: float = Field(default=120.0, gt=0)
    artifacts_dir: Path = Path("./data/artifacts")
    """Policy files, checkpoints, clips and exports: everything the database points to by path.
    Unset: `data_dir/artifacts`."""
    artifact_store: Literal["auto", "database", "directory"] = "auto"
    """Where artifacts live (`artifact_backend`): `auto` is `database` on PostgreSQL and
    `directory` on SQLite (`app.artifacts`)."""
    artifact_cache_dir: Path = Path("./data/artifact-cache")
    """This host's copies of database artifacts. Unset: `data_dir/artifact-cache`."""
    artifact_cache_bytes: int = Field(default=2 * 1024**3, ge=1024 * 1024)
    accel_redirect: bool = False
    """Answer clips with `X-Accel-Redirect` to the proxy's internal location
    (`app.web.proxy.ACCEL_LOCATION`) instead of sending their bytes."""
    torch_threads: int = Field(default=1, ge=1)
    checkpoint_every_s: float = Field(default=300.0, ge=0)
    allowed_origins: str = ""
    """Comma-separated origins (`scheme://host[:port]`) besides this site's own that may open
    WebSockets; kept normalised (`allowed_origin_list`)."""
    max_body_bytes: int = Field(default=64 * 1024, ge=1024)
    max_job_body_bytes: int = Field(default=1024 * 1024, ge=1024)
    participants_per_window: int = Field(default=30, gt=0)
    participants_window_s: float = Field(default=60.0, gt=0)
    joins_per_window: int = Field(default=30, gt=0)
    joins_window_s: float = Field(default=60.0, gt=0)
    login_failures_per_address: int = Field(default=20, gt=0)
    password_hash_concurrency: int = Field(default=2, ge=1)
    password_hash_wait_s: float = Field(default=3.0, ge=0)
    trusted_proxies: str = ""
    """Comma-separated addresses or networks of reverse proxies whose `X-Forwarded-For` is
    believed; empty: none (`trusted_proxy_list`)."""
    play_games_per_participant: int = Field(default=1, ge=1)
    play_max_games: int = Field(default=24, ge=1)
    play_max_paused: int = Field(default=100, ge=0)
    play_games_per_address: int = Field(default=8, ge=1)
    play_paused_per_address: int = Field(default=10, ge=1)
    study_open_max_clips: int = Field(default=100, ge=1)
    """The most clips opening one study may queue, recorded and rendered by the worker."""
    study_place_expiry_s: float = Field(default=3600.0, gt=0)
    """How long after their last answer an unfinished participant keeps their place toward a
    study's `target_participants`; then the place is given back to newcomers."""
    header_timeout_s: float = Field(default=10.0, gt=0)
    keep_alive_timeout_s: int = Field(default=30, gt=0)
    """How long an idle HTTP connection is kept open for the client's next request. uvicorn's
    5 s default let a participant's next answer or clip request (seconds apart) race the
    server's close of the connection it was sent on (docs/benchmarks.md, "Study")."""
    recorder_stall_s: float = Field(default=10.0, gt=0)
    web_processes: int = Field(default=1, ge=1, le=64)
    proxy_binary: str = "nginx"

    @field_validator("allowed_origins")
    @classmethod
    def _normalise_origins(cls, value: str) -> str:
        return ",".join(normalise_origin(item) for item in value.split(",") if item.strip())

    @property
    def allowed_origin_list(self) -> list[str]:
        return [item for item in self.allowed_origins.split(",") if item]

    @field_validator("trusted_proxies")
    @classmethod
    def _check_proxies(cls, value: str) -> str:
        items = [item.strip() for item in value.split(",") if item.strip()]
        for item in items:
            ipaddress.ip_network(item, strict=False)  # ValueError names the bad item
        return ",".join(items)

    @property
    def trusted_proxy_list(self) -> list[str]:
        return [item for item in self.trusted_proxies.split(",") if item]

    @model_validator(mode="after")
    def _derive_defaults(self) -> Settings:
        if "artifacts_dir" not in self.model_fields_set:
            self.artifacts_dir = self.data_dir / "artifacts"
        if "artifact_cache_dir" not in self.model_fields_set:
            self.artifact_cache_dir = self.data_dir / "artifact-cache"
        if not self.database_url:
            self.database_url = f"sqlite:///{(self.data_dir / 'humanlike.db').resolve()}"
        return self

    def cookie_warning(self) -> str | None:
        """What a server start warns of when the service listens beyond this machine while its
        login cookies may travel over plain HTTP (None on a loopback address, or once
        `cookie_secure` is on). Not on by default there: behind no TLS (`docker compose up` on
        a laptop) a secure cookie is never sent back, and no one could log in."""
        if self.cookie_secure:
            return None
        try:
            loopback = ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            loopback = self.host == "localhost"
        if loopback:
            return None
        return (
            f"HUMANLIKE_HOST={self.host} is reachable from other machines and "
            f"{ENV_PREFIX}COOKIE_SECURE is off: login cookies also travel over plain HTTP. Serve "
            f"it behind TLS and set {ENV_PREFIX}COOKIE_SECURE=true."
        )

    @property
    def is_sqlite(self) -> bool:
        return self.database_url.startswith("sqlite")

    @property
    def artifact_backend(self) -> Literal["database", "directory"]:
        """The artifact store in use: `HUMANLIKE_ARTIFACT_STORE`, `auto` resolved."""
        if self.artifact_store == "auto":
            return "directory" if self.is_sqlite else "database"
        return self.artifact_store

    def torch_device(self) -> str:
        """The torch device to train on: `auto` picks `cuda` when torch sees a GPU, else `cpu`.

        Raises `SettingsError` for `cuda` on a machine without one, rather than failing later
        inside a training job.
        """
        import torch  # here, not at the top: only training needs torch

        has_gpu = torch.cuda.is_available()
        if self.device == "auto":
            return "cuda" if has_gpu else "cpu"
        if self.device == "cuda" and not has_gpu:
            raise SettingsError(f"{ENV_PREFIX}DEVICE=cuda, but torch finds no CUDA device here")
        return self.device

    def ensure_dirs(self) -> None:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.artifacts_dir.mkdir(parents=True, exist_ok=True)

    def resolved_secret_key(self) -> str:
        """The configured key, else one generated on first use and kept under `data_dir`."""
        if self.secret_key:
            return self.secret_key
        key_file = self.data_dir / "secret_key"
        if not key_file.exists():
            self.data_dir.mkdir(parents=True, exist_ok=True)
            key_file.write_text(secrets.token_urlsafe(48))
            key_file.chmod(0o600)
        return key_file.read_text().strip()


def load_settings(**overrides: Any) -> Settings:
    """Read the environment (plus explicit overrides); raise `SettingsError` naming the variable."""
    try:
        return Settings(**overrides)
    except ValidationError as error:
        problems = []
        for item in error.errors():
            field = ".".join(str(part) for part in item["loc"]) or "settings"
            problems.append(f"{ENV_PREFIX}{field.upper()}: {item['msg']}")
        raise SettingsError("invalid configuration: " + "; ".join(problems)) from None


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, read once from the environment."""
    return load_settings()

"""The reverse proxy in front of several web processes: nginx, configured by the service.

`humanlike run --web-processes N` (and `serve`) with N > 1 starts N web processes on loopback
ports and one nginx on `HUMANLIKE_HOST:HUMANLIKE_PORT` (`nginx_config`), so the service stays one
URL. nginx (Debian's `nginx` package) was chosen over HAProxy and Caddy: it is already what most
deployments put in front for TLS, it proxies WebSockets with two headers, and its `hash ...
consistent` balancer gives the participant affinity the play service needs (docs/scaling.md
has the measurements behind the choice).

What the configuration does:

- **Participant affinity.** Requests are balanced by a consistent hash of the participant: the
  `?token=` of a client without cookies, else a `humanlike_route` cookie the proxy sets on the
  first answer to a browser, else the client address. A participant's sockets so reach the
  process that holds their game while it lives (a dropped socket resumes there, in memory); if
  that process is down, nginx tries the next one, which rebuilds the game by replay
  (`app.play.rebuild`).
- **WebSockets** upgraded (`Upgrade`, `Connection`), per-message deflate off end to end: the
  client's `Sec-WebSocket-Extensions` offer is dropped, so no hop compresses JPEG frames.
  Idle sockets are kept an hour (a hidden tab sends nothing).
- **The client's address** appended to `X-Forwarded-For`; the web processes believe it from
  127.0.0.1 (`HUMANLIKE_TRUSTED_PROXIES` gets it added), so the per-address throttles see
  clients, not the proxy. `Host` is passed unchanged (the WebSocket `Origin` check compares
  against it).
- **Clips at file-server cost.** An internal location, `ACCEL_LOCATION`, serves this host's
  artifact files (the artifact store's local copies, `ArtifactStore.served_root`): a web
  process that has decided who may fetch a clip answers `X-Accel-Redirect` there and nginx
  sends the file (sendfile, ranges, `HEAD`). No client reaches that location by its URL.
- **Kept-alive upstream connections**: up to 256 idle ones, closed after 20 s (before the web
  processes' `HUMANLIKE_KEEP_ALIVE_TIMEOUT_S`, 30 s by default, would close one under a
  request), so that many participants loading clips at once do not each open a connection.
- **No access log** (tokens travel in socket URLs); errors to stderr. Responses are not buffered
  to disk (clips stream through); request bodies up to 2 MiB are kept in memory and the web
  processes apply their own, smaller limits.

The files nginx needs (configuration, pid file, temporary folders) live under
`DATA_DIR/proxy`, so it runs as any user.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from pathlib import Path

from app.cli_support import CommandError

ROUTE_COOKIE = "humanlike_route"
ACCEL_LOCATION = "/_artifacts/"
"""The proxy's internal location of this host's artifact files (`X-Accel-Redirect` targets)."""
PROXY_DIR_NAME = "proxy"
SYSTEM_BINARY_DIRS = ("/usr/sbin", "/sbin", "/usr/local/sbin")


def find_proxy_binary(configured: str) -> str:
    """The nginx executable: `configured` as a path, else looked up on PATH and in the system
    binary folders (a non-root PATH often lacks /usr/sbin); `CommandError` naming the fix when
    there is none."""
    if os.sep in configured:
        if os.access(configured, os.X_OK):
            return configured
    else:
        search = os.pathsep.join([os.environ.get("PATH", ""), *SYSTEM_BINARY_DIRS])
        found = shutil.which(configured, path=search)
        if found:
            return found
    raise CommandError(
        f"several web processes need the nginx reverse proxy, and {configured!r} is not an "
        "executable here: install Debian's nginx (`apt-get install nginx`; `make test` does it "
        "as root) or point HUMANLIKE_PROXY_BINARY at it; one web process (the default) needs "
        "no proxy"
    )


def nginx_config(
    listen_host: str,
    listen_port: int,
    upstreams: Sequence[tuple[str, int]],
    run_dir: Path,
    served_root: Path,
) -> str:
    """The whole nginx.conf for a proxy on `listen_host:listen_port` in front of `upstreams`,
    its `ACCEL_LOCATION` serving the files under `served_root`."""
    servers = "\n".join(
        f"        server {host}:{port} max_fails=1 fail_timeout=2s;" for host, port in upstreams
    )
    listen = (
        f"[{listen_host}]:{listen_port}" if ":" in listen_host else f"{listen_host}:{listen_port}"
    )
    temp = {name: run_dir / name for name in ("body", "proxy", "fastcgi", "uwsgi", "scgi")}
    # Started by root, nginx's workers would run as `nobody`, who may not read the artifact
    # files the service wrote (its data directory is its own): they run as the service does.
    user = "user root;\n" if os.geteuid() == 0 else ""
    return f"""# Written by `humanlike run --web-processes {len(upstreams)}` (app/web/proxy.py).
daemon off;
{user}worker_processes 1;
pid {run_dir / "nginx.pid"};
error_log stderr warn;

events {{
    worker_connections 4096;
}}

http {{
    access_log off;
    server_tokens off;
    sendfile on;
    tcp_nodelay on;
    client_max_body_size 2m;
    client_body_buffer_size 2m;
    client_body_temp_path {temp["body"]};
    proxy_temp_path {temp["proxy"]};
    fastcgi_temp_path {temp["fastcgi"]};
    uwsgi_temp_path {temp["uwsgi"]};
    scgi_temp_path {temp["scgi"]};

    map $http_upgrade $connection_upgrade {{
        default upgrade;
        "" "";
    }}
    # Who the participant is, for the hash: a cookie-less client's token, else the route
    # cookie, else the client address.
    map $cookie_{ROUTE_COOKIE} $route_from_cookie {{
        "" $remote_addr;
        default $cookie_{ROUTE_COOKIE};
    }}
    map $arg_token $route_key {{
        "" $route_from_cookie;
        default $arg_token;
    }}
    map $cookie_{ROUTE_COOKIE} $route_cookie {{
        "" "{ROUTE_COOKIE}=$request_id; Path=/; HttpOnly; SameSite=Lax";
        default "";
    }}

    upstream humanlike_web {{
        hash $route_key consistent;
{servers}
        # Idle connections to the web processes kept for reuse: as many as participants load
        # clips at once, so a clip's request is not a new connection to the web process; closed
        # before the web process's own keep-alive timeout would close them under a request.
        keepalive 256;
        keepalive_timeout 20s;
    }}

    server {{
        listen {listen};

        location {ACCEL_LOCATION} {{
            internal;
            alias {served_root.resolve()}/;
            types {{ }}
            default_type video/mp4;
            add_header Set-Cookie $route_cookie always;
        }}

        location / {{
            proxy_pass http://humanlike_web;
            proxy_http_version 1.1;
            proxy_set_header Upgrade $http_upgrade;
            proxy_set_header Connection $connection_upgrade;
            proxy_set_header Sec-WebSocket-Extensions "";
            proxy_set_header Host $http_host;
            proxy_set_header X-Forwarded-For $proxy_add_x_forwarded_for;
            proxy_set_header X-Forwarded-Proto $scheme;
            proxy_buffering off;
            proxy_request_buffering on;
            proxy_connect_timeout 2s;
            proxy_read_timeout 1h;
            proxy_send_timeout 1h;
            proxy_next_upstream error timeout;
            add_header Set-Cookie $route_cookie always;
        }}
    }}
}}
"""


def write_nginx_config(
    data_dir: Path,
    listen_host: str,
    listen_port: int,
    upstreams: Sequence[tuple[str, int]],
    served_root: Path,
) -> Path:
    """Write the configuration (and make nginx's folders) under `data_dir/proxy`; its path."""
    run_dir = (data_dir / PROXY_DIR_NAME).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    for name in ("body", "proxy", "fastcgi", "uwsgi", "scgi"):
        (run_dir / name).mkdir(exist_ok=True)
    path = run_dir / "nginx.conf"
    served_root.mkdir(parents=True, exist_ok=True)
    path.write_text(nginx_config(listen_host, listen_port, upstreams, run_dir, served_root))
    return path


def nginx_command(binary: str, config_path: Path) -> list[str]:
    """nginx in the foreground on `config_path`, its prefix the configuration's folder (so it
    writes no file outside it)."""
    return [binary, "-p", str(config_path.parent), "-e", "stderr", "-c", str(config_path)]


def with_proxy_trusted(trusted_proxies: str) -> str:
    """`HUMANLIKE_TRUSTED_PROXIES` for a web process behind the local proxy: 127.0.0.1 added."""
    items = [item.strip() for item in trusted_proxies.split(",") if item.strip()]
    if "127.0.0.1" not in items:
        items.append("127.0.0.1")
    return ",".join(items)

"""The routers of the service, one module per audience.

`create_app` includes the `router` of each module imported here: adding a router is importing
its module and listing its `router` in `ROUTERS`. Routes are private unless marked public (see
`app.web.deps`).
"""

from __future__ import annotations

from fastapi import APIRouter

from app.web.routes import (
    admin,
    auth,
    clips,
    console,
    demos,
    jobs,
    play,
    recordings,
    studies,
    study,
)

ROUTERS: list[APIRouter] = [
    auth.router,
    admin.router,
    console.router,
    recordings.router,
    play.router,
    demos.router,
    jobs.router,
    clips.router,
    studies.router,
    study.router,
]

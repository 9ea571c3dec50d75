"""The routers of the service, one module per audience.

`create_app` includes the `router` of every module named in `ROUTER_MODULES`: adding a router is
adding its module here (one line). Each module exposes `router: fastapi.APIRouter`; routes are
private unless marked public (see `app.deps`).
"""

from __future__ import annotations

import importlib

from fastapi import APIRouter

ROUTER_MODULES: list[str] = [
    "app.routes.auth",
    "app.routes.admin",
    "app.routes.play",
    "app.routes.demos",
]


def all_routers() -> list[APIRouter]:
    return [importlib.import_module(name).router for name in ROUTER_MODULES]

"""docker-compose.yml and the Dockerfile agree with each other and with the settings.

No Docker engine runs here, so the file is parsed and checked: services, images, the shared data
volume, healthchecks, a scalable worker (and its GPU variant behind the `gpu` profile, with the
NVIDIA device reservation), the artifact store on the shared volume, and that every HUMANLIKE_
variable is a real setting.
"""

import re
from typing import Any

import pytest
import yaml
from sqlalchemy.engine import make_url

from app.cli import build_parser
from app.settings import ENV_PREFIX, Settings
from tests.conftest import PROJECT_ROOT

DEFAULTED_VARIABLE = re.compile(r"\$\{(?P<name>[A-Z_]+)(?::-(?P<default>[^}]*))?\}")


def with_defaults(value: Any) -> str:
    """`value` as docker compose would expand it with no variables set."""
    return DEFAULTED_VARIABLE.sub(lambda match: match.group("default") or "", str(value))


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load((PROJECT_ROOT / "docker-compose.yml").read_text())


def environment(service: dict[str, Any]) -> dict[str, str]:
    return {name: with_defaults(value) for name, value in service["environment"].items()}


def named_volume_at(service: dict[str, Any], target: str) -> str:
    for mount in service["volumes"]:
        source, _, mount_target = mount.partition(":")
        if mount_target == target:
            return source
    raise AssertionError(f"nothing is mounted at {target}")


APP_SERVICES = ("api", "worker", "worker-gpu")
WORKERS = ("worker", "worker-gpu")


def test_the_services_are_db_api_and_worker(compose: dict[str, Any]) -> None:
    default = {name for name, service in compose["services"].items() if "profiles" not in service}
    assert default == {"db", "api", "worker"}
    assert set(compose["services"]) == default | {"worker-gpu"}


def test_db_is_postgres_16_with_a_volume_and_a_healthcheck(compose: dict[str, Any]) -> None:
    db = compose["services"]["db"]
    assert db["image"] == "postgres:16"
    assert named_volume_at(db, "/var/lib/postgresql/data") in compose["volumes"]
    assert "pg_isready" in " ".join(db["healthcheck"]["test"])


def test_api_and_worker_are_one_image_from_the_dockerfile(compose: dict[str, Any]) -> None:
    api, worker = compose["services"]["api"], compose["services"]["worker"]
    assert api["build"] == worker["build"]
    assert api["image"] == worker["image"]
    dockerfile = PROJECT_ROOT / api["build"]["context"] / api["build"]["dockerfile"]
    text = dockerfile.read_text()
    assert re.search(r"^FROM python:3\.11", text, re.MULTILINE)
    assert "pyproject.toml" in text and "pip install" in text
    for copied in ("app", "agents", "games", "migrations", "static", "alembic.ini"):
        assert re.search(rf"^COPY {copied} ", text, re.MULTILINE), f"the image lacks {copied}"


def test_the_commands_exist_on_the_cli(compose: dict[str, Any]) -> None:
    for name in APP_SERVICES:
        program, subcommand = compose["services"][name]["command"]
        assert program == "humanlike"
        assert callable(build_parser().parse_args([subcommand]).handler)


def test_every_humanlike_variable_is_a_setting(compose: dict[str, Any]) -> None:
    for name in APP_SERVICES:
        for variable in environment(compose["services"][name]):
            assert variable.startswith(ENV_PREFIX), variable
            assert variable.removeprefix(ENV_PREFIX).lower() in Settings.model_fields, variable


def test_api_and_worker_reach_the_db_service_with_its_credentials(
    compose: dict[str, Any],
) -> None:
    db_environment = environment(compose["services"]["db"])
    for name in APP_SERVICES:
        service = compose["services"][name]
        url = make_url(environment(service)["HUMANLIKE_DATABASE_URL"])
        assert url.get_backend_name() == "postgresql"
        assert (url.host, url.port) == ("db", 5432)
        assert url.username == db_environment["POSTGRES_USER"]
        assert url.password == db_environment["POSTGRES_PASSWORD"]
        assert url.database == db_environment["POSTGRES_DB"]
        assert service["depends_on"]["db"]["condition"] == "service_healthy"


def test_api_and_worker_share_the_data_volume_at_the_data_dir(compose: dict[str, Any]) -> None:
    volumes = set()
    for name in APP_SERVICES:
        service = compose["services"][name]
        data_dir = environment(service)["HUMANLIKE_DATA_DIR"]
        volumes.add(named_volume_at(service, data_dir))
    assert len(volumes) == 1
    assert volumes <= set(compose["volumes"])


def test_the_artifact_store_is_on_the_shared_volume(compose: dict[str, Any]) -> None:
    for name in APP_SERVICES:
        service_environment = environment(compose["services"][name])
        data_dir = service_environment["HUMANLIKE_DATA_DIR"]
        artifacts = service_environment["HUMANLIKE_ARTIFACTS_DIR"]
        assert artifacts.startswith(data_dir.rstrip("/") + "/"), (name, artifacts)


def test_the_workers_scale(compose: dict[str, Any]) -> None:
    for name in WORKERS:
        worker = compose["services"][name]
        assert "container_name" not in worker
        assert "ports" not in worker
        assert worker["command"] == ["humanlike", "worker"]


def test_the_gpu_worker_is_a_profile_reserving_nvidia_gpus(compose: dict[str, Any]) -> None:
    worker, gpu = compose["services"]["worker"], compose["services"]["worker-gpu"]
    assert gpu["profiles"] == ["gpu"]
    assert (gpu["build"], gpu["image"]) == (worker["build"], worker["image"])
    assert environment(gpu)["HUMANLIKE_DEVICE"] == "cuda"
    assert environment(worker)["HUMANLIKE_DEVICE"] == "auto"
    assert gpu["depends_on"] == worker["depends_on"]
    (device,) = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia" and device["capabilities"] == ["gpu"]
    assert device["count"] == "all" or int(device["count"]) >= 1


def test_the_api_publishes_its_port_and_checks_its_health(compose: dict[str, Any]) -> None:
    api = compose["services"]["api"]
    port = environment(api)["HUMANLIKE_PORT"]
    assert any(with_defaults(mapping).endswith(f":{port}") for mapping in api["ports"])
    assert environment(api)["HUMANLIKE_HOST"] == "0.0.0.0"
    assert "/healthz" in " ".join(api["healthcheck"]["test"])

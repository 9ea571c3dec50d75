"""Settings: defaults, the HUMANLIKE_ prefix, derived paths, and errors that name the variable."""

from pathlib import Path

import pytest

from app.settings import Settings, SettingsError, get_settings, load_settings


def test_defaults_put_everything_under_data_dir(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.chdir(tmp_path)
    settings = load_settings()
    assert settings.data_dir == Path("data")
    assert settings.database_url == f"sqlite:///{tmp_path / 'data' / 'humanlike.db'}"
    assert settings.artifacts_dir == Path("data") / "artifacts"
    assert (settings.host, settings.port, settings.device) == ("127.0.0.1", 8000, "auto")
    assert settings.admin_password is None
    assert settings.is_sqlite


def test_environment_variables_with_the_prefix_configure_it(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("HUMANLIKE_DATA_DIR", str(tmp_path / "elsewhere"))
    monkeypatch.setenv("HUMANLIKE_PORT", "9100")
    monkeypatch.setenv("HUMANLIKE_HOST", "0.0.0.0")
    monkeypatch.setenv("HUMANLIKE_DEVICE", "cuda")
    monkeypatch.setenv("HUMANLIKE_ADMIN_PASSWORD", "from-the-env")
    monkeypatch.setenv("HUMANLIKE_CONSENT_TEXT", "Play a game for science.")
    monkeypatch.setenv("PORT", "1")  # unprefixed variables are not ours
    settings = get_settings()
    assert settings.port == 9100
    assert settings.host == "0.0.0.0"
    assert settings.device == "cuda"
    assert settings.admin_password == "from-the-env"
    assert settings.consent_text == "Play a game for science."
    assert settings.database_url == f"sqlite:///{tmp_path / 'elsewhere' / 'humanlike.db'}"
    assert settings.artifacts_dir == tmp_path / "elsewhere" / "artifacts"


def test_an_explicit_database_url_wins(monkeypatch: pytest.MonkeyPatch) -> None:
    url = "postgresql+psycopg://u:p@db:5432/humanlike"
    monkeypatch.setenv("HUMANLIKE_DATABASE_URL", url)
    settings = load_settings()
    assert settings.database_url == url
    assert not settings.is_sqlite


@pytest.mark.parametrize(
    ("variable", "value"),
    [
        ("HUMANLIKE_PORT", "eighty"),
        ("HUMANLIKE_PORT", "70000"),
        ("HUMANLIKE_DEVICE", "tpu"),
        ("HUMANLIKE_SESSION_MAX_AGE_S", "-5"),
        ("HUMANLIKE_WORKER_STALE_S", "soon"),
    ],
)
def test_a_malformed_value_is_an_error_naming_the_variable(
    monkeypatch: pytest.MonkeyPatch, variable: str, value: str
) -> None:
    monkeypatch.setenv(variable, value)
    with pytest.raises(SettingsError, match=variable):
        load_settings()


def test_generated_secret_key_is_kept_and_reused(tmp_path: Path) -> None:
    first = Settings(data_dir=tmp_path).resolved_secret_key()
    second = Settings(data_dir=tmp_path).resolved_secret_key()
    assert first == second
    assert len(first) >= 32
    assert (tmp_path / "secret_key").stat().st_mode & 0o077 == 0
    assert Settings(data_dir=tmp_path, secret_key="configured").resolved_secret_key() == (
        "configured"
    )


def test_ensure_dirs_creates_data_and_artifacts(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "d")
    settings.ensure_dirs()
    assert settings.artifacts_dir.is_dir()


@pytest.mark.parametrize(
    ("device", "has_gpu", "expected"),
    [("auto", True, "cuda"), ("auto", False, "cpu"), ("cpu", True, "cpu"), ("cuda", True, "cuda")],
)
def test_torch_device_resolution(
    monkeypatch: pytest.MonkeyPatch, device: str, has_gpu: bool, expected: str
) -> None:
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: has_gpu)
    assert Settings(device=device).torch_device() == expected


def test_asking_for_cuda_without_a_gpu_names_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SettingsError, match="HUMANLIKE_DEVICE=cuda"):
        Settings(device="cuda").torch_device()

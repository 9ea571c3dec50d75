"""Alembic builds exactly the models' schema and undoes it, on SQLite and on PostgreSQL."""

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, inspect, text

from app.db import alembic_config, downgrade, make_engine, migrate
from app.models import Base


def schema_differences(engine: Engine) -> list[object]:
    with engine.connect() as connection:
        context = MigrationContext.configure(connection, opts={"compare_type": True})
        return list(compare_metadata(context, Base.metadata))


def test_upgrade_head_yields_exactly_the_models(migrated_engine: Engine) -> None:
    assert schema_differences(migrated_engine) == []
    tables = set(inspect(migrated_engine).get_table_names())
    assert set(Base.metadata.tables) <= tables


def test_an_empty_database_differs_from_the_models(db_url: str) -> None:
    engine = make_engine(db_url)
    try:
        missing_tables = {
            diff[1].name for diff in schema_differences(engine) if diff[0] == "add_table"
        }
    finally:
        engine.dispose()
    assert missing_tables == set(Base.metadata.tables)


def test_downgrade_to_base_removes_every_table_and_upgrade_again_works(db_url: str) -> None:
    migrate(db_url)
    downgrade(db_url, "base")
    engine = make_engine(db_url)
    try:
        assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
        migrate(db_url)
        assert schema_differences(engine) == []
    finally:
        engine.dispose()


def test_0007_adds_the_replaced_token_to_participants_kept_as_they_were(db_url: str) -> None:
    migrate(db_url, "0006")
    engine = make_engine(db_url)
    try:
        with engine.begin() as connection:
            connection.execute(
                text("INSERT INTO participants (token_hash, created_at) VALUES ('h', :at)"),
                {"at": "2026-01-01 00:00:00"},
            )
        migrate(db_url)
        assert "replaced_token_hash" in {
            column["name"] for column in inspect(engine).get_columns("participants")
        }
        with engine.connect() as connection:
            rows = connection.execute(
                text("SELECT token_hash, replaced_token_hash FROM participants")
            ).all()
        assert [tuple(row) for row in rows] == [("h", None)]
        downgrade(db_url, "0006")
        engine.dispose()
        assert "replaced_token_hash" not in {
            column["name"] for column in inspect(engine).get_columns("participants")
        }
        with engine.connect() as connection:
            assert connection.execute(text("SELECT token_hash FROM participants")).all() == [("h",)]
    finally:
        engine.dispose()


def test_0008_adds_a_priority_to_jobs_kept_as_they_were_at_the_default(db_url: str) -> None:
    migrate(db_url, "0007")
    engine = make_engine(db_url)
    try:
        with engine.begin() as connection:
            connection.execute(
                text(
                    "INSERT INTO jobs (kind, status, params, demo_episode_ids, attempts, "
                    "max_attempts, cancel_requested, progress, log, created_at) VALUES ('noop', "
                    "'queued', '{}', '[]', 0, 3, false, '{}', '', :at)"
                ),
                {"at": "2026-01-01 00:00:00"},
            )
        migrate(db_url, "0008")
        engine.dispose()
        with engine.connect() as connection:
            rows = connection.execute(text("SELECT kind, status, priority FROM jobs")).all()
        assert [tuple(row) for row in rows] == [("noop", "queued", 0)]
        downgrade(db_url, "0007")
        engine.dispose()
        assert "priority" not in {column["name"] for column in inspect(engine).get_columns("jobs")}
        with engine.connect() as connection:
            assert connection.execute(text("SELECT kind FROM jobs")).all() == [("noop",)]
    finally:
        engine.dispose()


def test_migration_history_is_one_linear_chain() -> None:
    script = ScriptDirectory.from_config(alembic_config("sqlite://"))
    assert len(script.get_heads()) == 1
    assert len(script.get_bases()) == 1

"""The `lens` executable: lens_core's local commands plus the farm's.

lens_core never imports the farm (DESIGN.md), so the full command group is assembled
here, at the application layer: `admin` (API keys) and `serve` (the API under uvicorn)
live in this module; worker-side commands are named by import path and loaded only when
invoked, so the API's CLI never imports worker code.

Also runnable alone: `python -m services.cli admin create-key --name NAME [--owner OWNER] [--role admin]`.
"""

from __future__ import annotations

import importlib
import sys
import tempfile
from pathlib import Path

import click
from alembic import command as alembic_command
from alembic.script import ScriptDirectory
from alembic.util import CommandError
from pydantic import ValidationError
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError

from services.api.auth import BadOwner, check_owner, create_key, list_keys, revoke_key
from services.db import Database, SchemaTooNewError
from services.db import session as schema
from services.domain.vocabulary import Role
from services.settings import Settings, load_settings


def _settings() -> Settings:
    try:
        return load_settings()
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg']}" for e in exc.errors())
        raise click.ClickException(f"bad LENS_* settings: {problems}") from None


def _database(settings: Settings) -> Database:
    db = Database(settings.resolved_database_url)
    db.migrate()
    return db


@click.group()
def admin() -> None:
    """Manage API keys (stored hashed in the job store named by LENS_DATABASE_URL) and the job store's schema."""


@admin.command("create-key")
@click.option("--name", required=True, help="Who or what the key is for.")
@click.option("--owner", default=None, help="The owner (principal) the key acts for; several keys may share one. "
              "Its scenes and jobs are the owner's. Default: the key's name.")
@click.option("--role", type=click.Choice([role.value for role in Role]), default=Role.user.value, show_default=True,
              help="user: sees its owner's scenes and jobs only; admin: sees every owner's.")
def create_key_command(name: str, owner: str | None, role: str) -> None:
    """Create an API key and print it once (it cannot be shown again)."""
    settings = _settings()
    try:
        check_owner(name if owner is None else owner)
    except BadOwner as exc:
        raise click.BadParameter(str(exc), param_hint="--owner") from None
    db = _database(settings)
    try:
        with db.session() as session:
            key = create_key(session, settings.secret_key.get_secret_value(), name, owner, Role(role))
    finally:
        db.dispose()
    click.echo(f"id: {key.id} owner: {key.owner} role: {key.role}", err=True)
    click.echo(key.token)


@admin.command("list-keys")
def list_keys_command() -> None:
    """List API keys: id, prefix, name, owner, role, created, revoked."""
    db = _database(_settings())
    try:
        with db.session() as session:
            for key in list_keys(session):
                revoked = key.revoked_at.isoformat() if key.revoked_at else "-"
                click.echo(f"{key.id}\t{key.prefix}...\t{key.name}\t{key.owner}\t{key.role}\t"
                           f"{key.created_at.isoformat()}\t{revoked}")
    finally:
        db.dispose()


@admin.command("revoke-key")
@click.argument("key_id")
def revoke_key_command(key_id: str) -> None:
    """Revoke the API key KEY_ID (see list-keys)."""
    db = _database(_settings())
    try:
        with db.session() as session:
            if not revoke_key(session, key_id):
                raise click.ClickException(f"no active API key with id {key_id!r}")
    finally:
        db.dispose()
    click.echo(f"revoked {key_id}")


@admin.group("migrate", invoke_without_command=True)
@click.pass_context
def migrate_group(ctx: click.Context) -> None:
    """Migrate the job store's schema (Alembic; LENS_DATABASE_URL). Alone: upgrade to the newest revision."""
    if ctx.invoked_subcommand is None:
        ctx.invoke(upgrade_command, revision="head", sql=False)


def _run_schema_step(step):
    settings = _settings()
    db = Database(settings.resolved_database_url)
    try:
        return step(db)
    except SchemaTooNewError as exc:
        raise click.ClickException(str(exc)) from None
    except CommandError as exc:
        raise click.ClickException(f"revision: {exc}") from None
    except OperationalError as exc:
        url = make_url(settings.resolved_database_url).render_as_string(hide_password=True)
        raise click.ClickException(f"cannot reach the job store at {url}: {exc.orig}") from None
    finally:
        db.dispose()


@migrate_group.command("upgrade")
@click.argument("revision", default="head")
@click.option("--sql", is_flag=True, help="Print the SQL instead of running it (for a DBA to review or run).")
def upgrade_command(revision: str, sql: bool) -> None:
    """Upgrade the schema to REVISION (default: head, the newest)."""
    if sql:
        url = _settings().resolved_database_url
        alembic_command.upgrade(schema.alembic_config(url=url, output=sys.stdout), revision, sql=True)
        return
    reached = _run_schema_step(lambda db: schema.migrate(db.engine, revision))
    click.echo(f"job store schema at revision {reached}")


@migrate_group.command("downgrade")
@click.argument("revision")
def downgrade_command(revision: str) -> None:
    """Downgrade the schema to REVISION (a revision id, -1 for one step, or base to drop every farm table)."""
    reached = _run_schema_step(lambda db: schema.downgrade(db.engine, revision))
    click.echo(f"job store schema at revision {reached or 'base (empty)'}")


@migrate_group.command("current")
def current_command() -> None:
    """Print the database's revision and this code's newest; exit 1 when they differ."""
    def read(db: Database) -> str | None:
        with db.engine.connect() as connection:
            return schema.current_revision(connection)

    current, head = _run_schema_step(read), schema.head_revision()
    click.echo(f"database: {current or 'none (empty)'}\ncode:     {head}")
    if current != head:
        sys.exit(1)


@migrate_group.command("history")
def history_command() -> None:
    """List the revisions this code knows, newest first."""
    script = ScriptDirectory.from_config(schema.alembic_config())
    for revision in script.walk_revisions():
        click.echo(f"{revision.revision}  {revision.doc.splitlines()[0] if revision.doc else ''}")


@migrate_group.command("revision")
@click.option("-m", "--message", required=True, help="What the revision changes, e.g. 'jobs.owner column'.")
def revision_command(message: str) -> None:
    """For developers: write a new revision from the difference between the models and the newest revision
    (autogenerated against a scratch SQLite database; review and edit it before committing)."""
    head = schema.head_revision()
    with tempfile.TemporaryDirectory() as scratch:
        db = Database(f"sqlite:///{Path(scratch) / 'head.db'}")
        try:
            db.migrate()
            with db.engine.begin() as connection:
                script = alembic_command.revision(
                    schema.alembic_config(connection), message=message, autogenerate=True,
                    rev_id=f"{int(head) + 1:04d}",
                )
        finally:
            db.dispose()
    click.echo(script.path)


@click.command()
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", default=8000, show_default=True, type=int)
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1, 64), help="uvicorn processes.")
@click.option("--log-level", default="info", show_default=True)
@click.option("--timeout-worker-healthcheck", default=30, show_default=True, type=click.IntRange(1, 3600),
              help="Seconds a uvicorn process may take to answer the supervisor's ping before it is replaced "
              "(uvicorn's 5 s replaces processes still importing on a loaded machine, again and again).")
def serve(host: str, port: int, workers: int, log_level: str, timeout_worker_healthcheck: int) -> None:
    """Serve the farm API (settings from LENS_* variables).

    With several workers, /metrics sums every process's counts: they share PROMETHEUS_MULTIPROC_DIR (the
    variable's folder, emptied at start, or a temporary one removed at exit)."""
    import uvicorn

    from services.prometheus_env import multiprocess_mode

    _settings()  # fail fast, with a readable message, before uvicorn starts
    with multiprocess_mode(workers):
        uvicorn.run(
            "services.api.main:create_app", factory=True, host=host, port=port, workers=workers, log_level=log_level,
            timeout_worker_healthcheck=timeout_worker_healthcheck,
        )


class LensGroup(click.Group):
    """lens_core's command group plus farm commands, some loaded lazily by "module:attribute"."""

    def __init__(self, *args, lazy_commands: dict[str, str] | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.lazy_commands = dict(lazy_commands or {})

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*super().list_commands(ctx), *self.lazy_commands})

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name in self.lazy_commands:
            module_name, attribute = self.lazy_commands[name].split(":")
            return getattr(importlib.import_module(module_name), attribute)
        return super().get_command(ctx, name)


def _build_main() -> LensGroup:
    from lens_core.cli import main as core

    return LensGroup(
        name="lens",
        help=core.help,
        params=list(core.params),
        context_settings=core.context_settings,
        commands={**core.commands, "admin": admin, "serve": serve},
        lazy_commands={
            "worker": "workers.cli:worker",
            "trainer": "workers.cli:trainer",
            "farm": "lens_client.cli:farm",
        },
    )


main = _build_main()

if __name__ == "__main__":
    sys.exit(main())

"""The ``segxfer`` command line: the library's offline verbs plus the service's.

The library (:mod:`segxfer.cli`) may not import the service, so the console script
lives here and registers the library's commands (``segment``, ``demo``, ``transfer``,
``experiment``, with its ``--version``/``--verbose`` callback) beside these:

* ``segxfer serve`` runs the HTTP API (uvicorn) — on SQLite with an in-process worker
  by default, so one command is a whole service; ``--demo`` loads four synthetic mugs;
* ``segxfer worker`` runs a job worker on ``SEGXFER_DATABASE_URL`` (scale out by
  starting more);
* ``segxfer db upgrade`` migrates the database to the current schema;
* ``segxfer backup`` / ``segxfer restore`` write and read back one archive of the
  database and the data dir (:mod:`segxferd.store.backup`);
* client verbs talk to a running service (``--url``, default ``$SEGXFER_URL`` or
  ``http://127.0.0.1:8000``): ``upload``, ``categories``, ``meshes``, ``grasps``,
  ``grasp``, ``clusters``, ``label``, ``label-cluster``, ``unlabel``, ``jobs``, ``job``, ``cancel``,
  ``process`` (queue a category's segmentation again), ``export`` (a category as JSON Lines, ACRONYM HDF5, GLB or GraspNet rows) and ``import``
  (a category from its JSON Lines export, or ACRONYM grasps onto a mesh).
  ``--json`` prints the API's JSON instead of a table. An error answer prints the
  problem's detail and exits 1.

Server-side modules (FastAPI, SQLAlchemy, the workers, uvicorn) are imported only by
the verbs that need them.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import httpx
import typer
from pydantic import BaseModel
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

import segxfer.cli as library
from segxferd.cli_keys import check_serve_access, keys_app
from segxferd.client import (
    FINAL_STATES,
    STAGES,
    ApiError,
    Client,
    JobFailed,
    NotFound,
    StageFailed,
)

__all__ = ["app", "main", "make_client"]

log = logging.getLogger(__name__)

app = typer.Typer(
    name="segxfer",
    help=(
        "Segment categories of meshes into functional parts and transfer grasps between "
        "them (CASE 2017): offline verbs, and the grasp-database service and its client."
    ),
    no_args_is_help=True,
    add_completion=False,
)
# The library's callback (--version, --verbose) and its offline verbs, unchanged.
app.registered_callback = library.app.registered_callback
app.registered_commands += library.app.registered_commands

db_app = typer.Typer(help="The service's database.", no_args_is_help=True)
app.add_typer(db_app, name="db")
app.add_typer(keys_app, name="keys")

err = Console(stderr=True, soft_wrap=True)


class _Out:
    """stdout as a rich console made when printing (so it follows redirection), 120
    columns wide when stdout is not a terminal."""

    def print(self, *objects: Any, **kwargs: Any) -> None:
        tty = sys.stdout.isatty()
        Console(width=None if tty else 120).print(*objects, **kwargs)


out = _Out()

MESH_SUFFIXES = (".off", ".obj", ".stl", ".ply", ".glb", ".zip")

UrlOpt = Annotated[
    str | None,
    typer.Option(
        "--url",
        envvar="SEGXFER_URL",
        help="The service's URL [default: http://127.0.0.1:8000].",
        show_envvar=True,
    ),
]
KeyOpt = Annotated[
    str | None,
    typer.Option(
        "--key",
        envvar="SEGXFER_API_KEY",
        help="API key sent as Authorization: Bearer (segxfer keys create) [default: none].",
        show_envvar=True,
    ),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the API's JSON instead of a table.")]
WaitOpt = Annotated[bool, typer.Option("--wait", help="Follow the jobs until they finish.")]
WaitForOpt = Annotated[
    str | None,
    typer.Option(
        "--wait-for",
        metavar="STAGE",
        help="Wait until the category's stage is done: segmented, clustered (ready for "
        "grasps) or aligned (its segment pairs registered ahead of time too).",
    ),
]
CategoryArg = Annotated[int, typer.Argument(help="Category id.")]


def main() -> None:  # pragma: no cover - console entry point
    """The ``segxfer`` console script."""
    app()


# --------------------------------------------------------------------------- helpers


def make_client(url: str | None) -> Client:
    """The client the verbs use (tests replace this function)."""
    return Client(url)


def _note(message: str) -> None:
    """A plain line on stderr."""
    typer.echo(message, err=True)


def _fail(message: str) -> typer.Exit:
    err.print("[red]error:[/] " + escape(message), highlight=False)
    return typer.Exit(1)


@contextmanager
def _client(url: str | None, key: str | None = None) -> Iterator[Client]:
    """A client (sending ``key`` when given); API errors, unreachable servers and failed
    jobs exit 1 with a message."""
    client = make_client(url)
    if key:
        client.api_key = key
    try:
        yield client
    except ApiError as exc:
        extra = ""
        if isinstance(exc.body.get("file"), str) and exc.body["file"] not in exc.detail:
            extra = f" ({exc.body['file']})"
        raise _fail(f"{exc.detail}{extra} [{exc.status} {exc.slug}]") from exc
    except httpx.TransportError as exc:
        raise _fail(f"cannot reach the service at {client.base_url}: {exc}") from exc
    except JobFailed as exc:
        raise _fail(str(exc)) from exc
    except TimeoutError as exc:
        raise _fail(str(exc)) from exc
    finally:
        client.close()


def _dump(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, (list, tuple)):
        return [_dump(v) for v in value]
    return value


def _print_json(value: Any) -> None:
    typer.echo(json.dumps(_dump(value), indent=2))


def _show(
    value: Any,
    as_json: bool,
    title: str,
    columns: Sequence[str],
    rows: Callable[[], Sequence[Sequence[Any]]],
) -> None:
    """``value`` as the API's JSON with ``--json``, else a table of ``rows()``."""
    if as_json:
        _print_json(value)
    else:
        out.print(_table(title, columns, rows()))


def _fmt(x: float | None, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def _vec(v: Sequence[float]) -> str:
    return "(" + ", ".join(f"{x:.4f}" for x in v) + ")"


def _table(title: str | None, columns: Sequence[str], rows: Sequence[Sequence[Any]]) -> Table:
    table = Table(title=title)
    for c in columns:
        table.add_column(c, overflow="fold")
    for row in rows:
        table.add_row(*(Text("—" if v is None else str(v)) for v in row))
    return table


def _job_rows(jobs: Sequence[Any]) -> list[list[Any]]:
    return [
        [
            j.id,
            j.kind,
            j.status,
            f"{100 * j.progress:.0f} %",
            (j.progress_message or "") if j.status in ("queued", "running") else "",
            j.attempts,
            j.error or "",
        ]
        for j in jobs
    ]


JOB_COLUMNS = ("id", "kind", "status", "progress", "message", "attempts", "error")


def _job_progress() -> Progress:
    """A progress bar per job or stage on stderr: description, bar, percent, elapsed
    time and the job's message (hidden when stderr is not a terminal)."""
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f} %"),
        TimeElapsedColumn(),
        TextColumn("{task.fields[message]}"),
        console=err,
        disable=not err.is_terminal,
    )


def _follow(client: Client, job_ids: Sequence[int], poll: float = 0.5) -> list[Any]:
    """Poll jobs until every one ends, with a progress bar each (on a terminal).
    Returns their final states."""
    final: dict[int, Any] = {}
    with _job_progress() as bar:
        tasks: dict[int, TaskID] = {}
        while True:
            for job_id in job_ids:
                if job_id in final:
                    continue
                job = client.job(job_id)
                if job_id not in tasks:
                    tasks[job_id] = bar.add_task(f"job {job_id} {job.kind}", total=1.0, message="")
                message = job.progress_message or job.status
                if job.status == "queued" and job.error:
                    message = f"retrying after: {job.error}"
                bar.update(tasks[job_id], completed=job.progress, message=message)
                if job.status in FINAL_STATES:
                    final[job_id] = job
                    bar.update(
                        tasks[job_id],
                        completed=1.0 if job.status == "succeeded" else job.progress,
                        message=job.status if not job.error else f"{job.status}: {job.error}",
                    )
            if len(final) == len(job_ids):
                break
            time.sleep(poll)
    return [final[i] for i in job_ids]


def _check_stage(stage: str | None) -> None:
    if stage is not None and stage not in STAGES:
        raise _fail(f"--wait-for must be one of {', '.join(STAGES)}, got {stage!r}")


def _stage_text(stage: Any) -> str:
    """``done``, or ``running (job 5, 41 %)``."""
    if stage.state == "done":
        return "done"
    job = f"job {stage.job_id}" if stage.job_id is not None else ""
    pct = f"{100 * stage.progress:.0f} %" if stage.progress is not None else ""
    detail = ", ".join(x for x in (job, pct) if x)
    return stage.state + (f" ({detail})" if detail else "")


def _stages_line(cat: Any) -> str | None:
    """``segmented done, clustered done, aligned running (job 5, 41 %)``, and a note
    when the category takes grasps while its alignment is not done."""
    if cat.stages is None:
        return None
    line = ", ".join(f"{name} {_stage_text(getattr(cat.stages, name))}" for name in STAGES)
    if cat.stages.clustered.state == "done" and cat.stages.aligned.state != "done":
        line += (
            " — ready for grasps: grasp jobs run before the alignment, which registers "
            "only what propagation has not yet"
        )
    return line


def _follow_stage(client: Client, category_id: int, stage: str, poll: float = 0.5) -> Any:
    """Poll the category until ``stage`` is done, with a progress bar (on a terminal)
    for the job working on it. Returns the category, or raises :class:`StageFailed`."""
    with _job_progress() as bar:
        task = bar.add_task(f"category {category_id} {stage}", total=1.0, message="")

        def show(cat: Any) -> None:
            if cat.stages is not None:
                state = getattr(cat.stages, stage)
                bar.update(task, completed=state.progress or 0.0, message=_stage_text(state))

        return client.wait_for_stage(category_id, stage, poll=poll, on_progress=show)


def _report_jobs(jobs: Sequence[Any], as_json: bool) -> None:
    if as_json:
        return
    for j in jobs:
        colour = "green" if j.status == "succeeded" else "red"
        tail = f": {j.error}" if j.error and j.status != "succeeded" else ""
        err.print(f"job {j.id} ({j.kind}) [{colour}]{j.status}[/]" + escape(tail), highlight=False)


def _db_where(url: str) -> str:
    from sqlalchemy import make_url

    u = make_url(url)
    if u.get_backend_name() == "sqlite":
        return f"SQLite file {Path(u.database or ':memory:').resolve()}"
    return u.render_as_string(hide_password=True)


# --------------------------------------------------------------------------- server verbs


class _StderrHandler(logging.StreamHandler):
    """A stream handler that writes to ``sys.stderr`` as it is at each record, not as
    it was when the handler was made (a test runner's captured stream closes)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property  # type: ignore[override]
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:  # StreamHandler.__init__ and setStream set it
        return None


def _log_to_stderr(level: str) -> None:
    """Send the segxfer/segxferd loggers to stderr at ``level`` (uvicorn's names; its
    ``trace`` is debug here), in uvicorn's layout, so a service's own messages — a
    failed job, the demo's check — appear beside the server's. They stop propagating
    to the root logger, whose handler (the CLI's ``basicConfig``) would print each
    one a second time in the other layout."""
    number = logging.getLevelName("DEBUG" if level.lower() == "trace" else level.upper())
    if not isinstance(number, int):
        raise typer.BadParameter(f"unknown log level {level!r}", param_hint="--log-level")
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(levelname)-9s %(name)s: %(message)s"))
    for name in ("segxfer", "segxferd"):
        logger = logging.getLogger(name)
        if not any(getattr(h, "_segxfer_cli", False) for h in logger.handlers):
            handler._segxfer_cli = True  # type: ignore[attr-defined]
            logger.addHandler(handler)
        logger.setLevel(number)
        logger.propagate = False


@app.command()
def serve(
    host: Annotated[str, typer.Option(help="Interface to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port to listen on.")] = 8000,
    demo: Annotated[bool, typer.Option("--demo", help="Load the demo category (4 mugs).")] = False,
    worker: Annotated[
        bool | None,
        typer.Option(
            "--worker/--no-worker",
            help="Run a job worker in the process [default: on for SQLite, off for Postgres].",
            show_default=False,
        ),
    ] = None,
    log_level: Annotated[str, typer.Option(help="uvicorn's log level.")] = "info",
    insecure_open: Annotated[
        bool,
        typer.Option(
            "--insecure-open",
            help="Serve a non-loopback address even without API keys (anyone may write).",
        ),
    ] = False,
) -> None:
    """Run the HTTP API (docs at /docs); on SQLite with an in-process worker by default.

    Open (no key needed) only on 127.0.0.1/localhost/::1 while the database has no API
    key; any other address refuses to start without one unless --insecure-open."""
    import uvicorn

    from segxferd.api.server import uvicorn_config
    from segxferd.service import create_service
    from segxferd.settings import Settings

    _log_to_stderr(log_level)
    settings = Settings()
    if worker is None:
        worker = settings.database_url.startswith("sqlite")
    _note(
        f"segxfer: database {_db_where(settings.database_url)}; "
        f"in-process worker {'on' if worker else 'off'}"
        + ("; demo category on start" if demo else "")
    )
    if not worker:
        _note("segxfer: jobs wait for a `segxfer worker` on the same database")
    check_serve_access(host, insecure_open, settings)
    application = create_service(settings, worker=worker, demo=demo)
    config = uvicorn_config(application, settings, host=host, port=port, log_level=log_level)
    uvicorn.Server(config).run()


@app.command("worker")
def worker_cmd(
    max_jobs: Annotated[
        int | None, typer.Option("--max-jobs", help="Stop after this many jobs [default: never].")
    ] = None,
    kinds: Annotated[
        list[str] | None,
        typer.Option(
            "--kinds",
            help="Only these job kinds (repeat, or comma-separate) [default: every kind].",
        ),
    ] = None,
    log_level: Annotated[str, typer.Option(help="Log level of the worker's messages.")] = "info",
) -> None:
    """Run a job worker on SEGXFER_DATABASE_URL until SIGINT/SIGTERM (or --max-jobs).

    Migrates the database first. Each job runs in a child process, killed on cancel
    or past SEGXFER_JOB_TIME_LIMIT / SEGXFER_JOB_MEMORY_LIMIT. The first signal gives
    the current job SEGXFER_JOB_SHUTDOWN_GRACE seconds to finish, then kills it and
    gives it back to the queue; a second one does so at once.
    """
    import threading

    from segxferd.settings import Settings
    from segxferd.store.db import make_engine, make_sessionmaker, upgrade
    from segxferd.store.jobs import JobKind
    from segxferd.workers.runner import make_worker

    selected = [k.strip() for item in kinds or [] for k in item.split(",") if k.strip()]
    unknown = sorted(set(selected) - {k.value for k in JobKind})
    if unknown:
        raise typer.BadParameter(
            f"unknown job kind {unknown[0]!r} (known: {', '.join(k.value for k in JobKind)})",
            param_hint="--kinds",
        )
    _log_to_stderr(log_level)
    settings = Settings()
    engine = make_engine(settings.database_url)
    try:
        upgrade(engine)
        extra: dict[str, Any] = {"kinds": selected} if selected else {}
        w = make_worker(make_sessionmaker(engine), settings, **extra)
        stop = threading.Event()

        def _on_signal(signum: int, _frame: Any) -> None:
            # no rich (or logging) in a signal handler: it may interrupt them mid-call
            name = signal.Signals(signum).name
            if stop.is_set():
                os.write(2, f"segxfer worker: {name} again, exiting now\n".encode())
                raise SystemExit(130)
            stop.set()
            os.write(
                2,
                f"segxfer worker: {name}, stopping: the current job has "
                f"{settings.job_shutdown_grace:g} s to finish, then it is given back "
                "(again to stop at once)\n".encode(),
            )

        previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            _note(
                f"segxfer worker {w.worker_id}: database {_db_where(settings.database_url)}"
                + (f"; dask scheduler {settings.dask_scheduler}" if settings.dask_scheduler else "")
                + (f"; kinds {', '.join(selected)}" if selected else "")
            )
            done = w.run(stop_event=stop, max_jobs=max_jobs)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        _note(f"segxfer worker {w.worker_id}: {done} job(s) processed")
    finally:
        engine.dispose()


@db_app.command("upgrade")
def db_upgrade() -> None:
    """Migrate SEGXFER_DATABASE_URL (or the SQLite file) to the current schema (alembic head)."""
    from segxferd.settings import Settings
    from segxferd.store.db import make_engine, upgrade

    settings = Settings()
    engine = make_engine(settings.database_url)
    try:
        upgrade(engine)
    finally:
        engine.dispose()
    out.print(f"database {_db_where(settings.database_url)} is at the current schema")


def _backup_summary(verb: str, path: Path, m: Any) -> str:
    return (
        f"{verb} {path}: {m.backend} database at schema revision {m.schema_revision}, "
        f"{sum(m.tables.values())} rows in {len(m.tables)} tables, {len(m.files)} data files"
    )


@app.command("backup")
def backup_cmd(
    path: Annotated[Path, typer.Argument(help="The archive to write (a .tar.gz).")],
    force: Annotated[bool, typer.Option("--force", help="Replace an existing archive.")] = False,
) -> None:
    """Back up SEGXFER_DATABASE_URL and SEGXFER_DATA_DIR into one archive.

    Safe while the service runs: SQLite is copied with its online backup API, Postgres
    with pg_dump (custom format), each one consistent snapshot.
    """
    from segxferd.errors import ServiceError
    from segxferd.settings import Settings
    from segxferd.store.backup import backup

    settings = Settings()
    try:
        manifest = backup(settings.database_url, settings.data_dir, path, force=force)
    except ServiceError as exc:
        raise _fail(str(exc)) from exc
    typer.echo(_backup_summary("backup", path, manifest))


@app.command("restore")
def restore_cmd(
    path: Annotated[Path, typer.Argument(help="An archive written by `segxfer backup`.")],
    force: Annotated[
        bool, typer.Option("--force", help="Replace a database or data dir that holds data.")
    ] = False,
) -> None:
    """Restore SEGXFER_DATABASE_URL and SEGXFER_DATA_DIR from a backup archive.

    Stop the service first. Refuses an archive of another backend or a newer schema
    revision, and a target that holds data unless --force; checks everything before
    replacing anything, and migrates an older archive to the current schema.
    """
    from segxferd.errors import ServiceError
    from segxferd.settings import Settings
    from segxferd.store.backup import restore

    settings = Settings()
    try:
        manifest = restore(path, settings.database_url, settings.data_dir, force=force)
    except ServiceError as exc:
        raise _fail(str(exc)) from exc
    typer.echo(_backup_summary("restored", path, manifest))


# --------------------------------------------------------------------------- client verbs


def _expand(paths: Sequence[Path]) -> list[Path]:
    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(
                q for q in p.iterdir() if q.is_file() and q.suffix.lower() in MESH_SUFFIXES
            )
            if not found:
                raise _fail(f"{p}: folder holds no mesh files or zips")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise _fail(f"{p}: no such file or folder")
    return files


def _resolve_category(
    client: Client,
    ref: str,
    create: bool,
    params: dict[str, Any] | None,
    size: dict[str, Any] | None = None,
) -> Any:
    """The category named or numbered ``ref``; created (with ``params`` and the upload's
    ``size``: physical_size, scale or units) when missing and ``create``."""
    if ref.isdigit():
        try:
            return client.category(int(ref))
        except NotFound:
            pass
    for c in client.iter_categories():
        if c.name == ref:
            if params:
                _note(
                    f"note: category {c.name!r} exists; --params ignored (they are set at creation)"
                )
            return c
    if not create:
        raise _fail(f"no category {ref!r} (pass --create to create it)")
    category = client.create_category(ref, {**(params or {}), **(size or {})})
    _note(f"created category {category.name!r} (id {category.id})")
    return category


@app.command()
def upload(
    category: Annotated[str, typer.Argument(help="Category name or id.")],
    files: Annotated[list[Path], typer.Argument(help="Mesh files, zips of them, or folders.")],
    create: Annotated[
        bool, typer.Option("--create/--no-create", help="Create the category when missing.")
    ] = True,
    params: Annotated[
        str | None,
        typer.Option(help="Parameters of a new category, JSON (e.g. '{\"seed\": 1}')."),
    ] = None,
    units: Annotated[
        str | None,
        typer.Option(
            help="The files' unit: mm, cm, m or in (the category's, when it is created "
            "now; else these files', where the category declares no size)."
        ),
    ] = None,
    scale: Annotated[float | None, typer.Option(help="Metres per file unit (as --units).")] = None,
    physical_size: Annotated[
        float | None,
        typer.Option(help="Metres of each mesh's longest oriented extent (as --units)."),
    ] = None,
    wait: WaitOpt = False,
    wait_for: WaitForOpt = None,
    url: UrlOpt = None,
    key: KeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Upload meshes into a category (created when missing); --wait follows the jobs it
    queued (segmentation and clustering: then the category takes grasps), --wait-for
    STAGE waits until that stage is done (aligned: the alignment job too)."""
    _check_stage(wait_for)
    parsed = None
    if params is not None:
        try:
            parsed = json.loads(params)
        except json.JSONDecodeError as exc:
            raise _fail(f"--params is not JSON: {exc}") from exc
        if not isinstance(parsed, dict):
            raise _fail("--params must be a JSON object")
    paths = _expand(files)
    size = {"units": units, "scale": scale, "physical_size": physical_size}
    size = {k: v for k, v in size.items() if v is not None}
    with _client(url, key) as client:
        cat = _resolve_category(client, category, create, parsed, size)
        result = client.upload(cat.id, paths, **size)
        finals = _follow(client, [j.id for j in result.jobs]) if wait and result.jobs else []
        staged, stage_error = _wait_stage(client, cat.id, wait_for, wait or bool(finals))
    if as_json:
        body = result.model_dump(mode="json")
        if wait:
            body["jobs"] = [j.model_dump(mode="json") for j in finals] or body["jobs"]
        if wait_for is not None and staged is not None:
            body["category"] = staged.model_dump(mode="json")
        _print_json(body)
    else:
        out.print(
            _table(
                f"category {cat.name} (id {cat.id})",
                ("mesh", "name", "faces", "vertices", "scale", "units", "new"),
                [
                    [
                        m.id,
                        m.name,
                        m.n_faces,
                        m.n_vertices,
                        f"{m.scale:g}",
                        m.units,
                        "yes" if m.created else "no",
                    ]
                    for m in result.meshes
                ],
            )
        )
        for m in result.meshes:
            for warning in m.warnings:
                err.print("[yellow]warning:[/] " + escape(warning), highlight=False)
        if result.jobs and not wait:
            typer.echo(
                "queued: "
                + ", ".join(f"job {j.id} ({j.kind})" for j in result.jobs)
                + f" — follow with `segxfer job {result.jobs[0].id} --wait`"
            )
        elif not result.jobs:
            typer.echo("every file was already in the category: nothing to do")
        _report_jobs(finals, as_json)
        _report_stages(staged, stage_error)
    if any(j.status != "succeeded" for j in finals) or stage_error is not None:
        raise typer.Exit(1)


def _wait_stage(
    client: Client, category_id: int, stage: str | None, read: bool
) -> tuple[Any | None, str | None]:
    """With ``stage``, wait until it is done; else, when ``read``, the category as it
    is now. Returns ``(category or None, why the stage failed or None)``."""
    if stage is None:
        return (client.category(category_id) if read else None), None
    try:
        return _follow_stage(client, category_id, stage), None
    except StageFailed as exc:
        return exc.category, str(exc)


def _report_stages(cat: Any | None, error: str | None) -> None:
    if cat is None:
        return
    line = _stages_line(cat)
    if line is not None:
        typer.echo(f"category {cat.id}: {line}")
    if error is not None:
        err.print("[red]" + escape(error) + "[/]", highlight=False)


@app.command()
def categories(url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """List the categories with their status and counts."""
    with _client(url, key) as client:
        rows = client.categories()
    if as_json:
        _print_json(rows)
        return
    cols = (
        "id",
        "name",
        "status",
        "meshes",
        "segmented",
        "clusters",
        "grasps",
        "transferred",
        "jobs",
        "aligned",
    )
    data = []
    for c in rows:
        n = c.counts
        aligned = _stage_text(c.stages.aligned) if c.stages is not None else None
        data.append(
            [c.id, c.name, c.status + (f" ({c.error})" if c.error else "")]
            + (
                [
                    n.meshes,
                    n.segmented_meshes,
                    n.clusters,
                    n.grasps,
                    n.transferred_grasps,
                    n.active_jobs,
                ]
                if n is not None
                else [None] * 6
            )
            + [aligned]
        )
    out.print(_table("categories", cols, data))


@app.command()
def meshes(
    category: CategoryArg, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False
) -> None:
    """List the meshes of a category."""
    with _client(url, key) as client:
        rows = client.meshes(category)
    _show(
        rows,
        as_json,
        f"meshes of category {category}",
        ("id", "name", "format", "faces", "scale (m/unit)", "segmented"),
        lambda: [
            [m.id, m.name, m.format, m.n_faces, f"{m.scale:g}", "yes" if m.segmented else "no"]
            for m in rows
        ],
    )


@app.command()
def clusters(
    category: CategoryArg, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False
) -> None:
    """List the clusters of a category: how many meshes each covers, how big its parts are.

    A cluster's "area share" is the median share of its segments in their meshes'
    area: on mugs the handles' cluster is the one with a small share, the bodies'
    the one near 1. Label a cluster with ``segxfer label-cluster ID NAME``.
    """
    with _client(url, key) as client:
        found = client.clusters(category)
        meshes_ = client.meshes(category)
        segments = [s for m in meshes_ if m.segmented for s in client.segments(m.id)]
    mesh_area: dict[int, float] = {}
    for s in segments:
        mesh_area[s.mesh_id] = mesh_area.get(s.mesh_id, 0.0) + s.area
    by_id = {s.id: s for s in segments}
    rows = []
    for c in found:
        members = [by_id[i] for i in c.segment_ids if i in by_id]
        shares = sorted(s.area / mesh_area[s.mesh_id] for s in members if mesh_area[s.mesh_id] > 0)
        rows.append(
            {
                "id": c.id,
                "index": c.index,
                "segments": len(c.segment_ids),
                "meshes": len({s.mesh_id for s in members}),
                "area_share": shares[len(shares) // 2] if shares else None,
                "labels": [label.name for label in c.labels],
            }
        )
    _show(
        rows,
        as_json,
        f"clusters of category {category} ({len(meshes_)} meshes)",
        ("id", "index", "segments", "meshes", "area share", "labels"),
        lambda: [
            [
                r["id"],
                r["index"],
                r["segments"],
                r["meshes"],
                _fmt(r["area_share"]),
                ", ".join(r["labels"]),
            ]
            for r in rows
        ],
    )


def _grasp_rows(grasps: Sequence[Any]) -> list[list[Any]]:
    return [
        [
            g.id,
            g.mesh_id,
            g.kind,
            _fmt(g.robustness),
            _fmt(g.width, 4),
            g.segment_id,
            g.cluster_id,
            g.parent_id,
            ", ".join(g.labels or []),
        ]
        for g in grasps
    ]


GRASP_COLUMNS = (
    "id",
    "mesh",
    "kind",
    "robustness",
    "width (m)",
    "segment",
    "cluster",
    "from",
    "labels",
)


@app.command()
def grasps(
    mesh: Annotated[int, typer.Argument(help="Mesh id.")],
    label: Annotated[str | None, typer.Option(help="Only grasps carrying this label.")] = None,
    min_robustness: Annotated[
        float | None,
        typer.Option(
            "--min-robustness",
            help="Robustness (estimated probability of force closure, 0-1) at least this; "
            "about 0.3 under the default model (README, Robustness).",
        ),
    ] = None,
    kind: Annotated[
        str | None, typer.Option(help="human, sampled, imported or transferred.")
    ] = None,
    cluster: Annotated[
        int | None, typer.Option(help="Only grasps on this cluster's segments.")
    ] = None,
    min_confidence: Annotated[
        float | None,
        typer.Option(
            "--min-confidence",
            help="Transferred grasps predicted to work at least this likely (0-1); originals pass.",
        ),
    ] = None,
    limit: Annotated[int, typer.Option(help="At most this many.")] = 50,
    url: UrlOpt = None,
    key: KeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Grasps of a mesh, most robust first."""
    with _client(url, key) as client:
        page = client.grasps(
            mesh,
            label=label,
            min_robustness=min_robustness,
            kind=kind,
            cluster=cluster,
            min_confidence=min_confidence,
            limit=limit,
            labels=True,
        )
    if as_json:
        _print_json(page)
        return
    out.print(_table(f"grasps of mesh {mesh}", GRASP_COLUMNS, _grasp_rows(page.items)))
    if page.next_cursor:
        typer.echo(f"(more than {len(page.items)}; raise --limit)")


@app.command()
def grasp(
    grasp_id: Annotated[int, typer.Argument(metavar="ID", help="Grasp id.")],
    url: UrlOpt = None,
    key: KeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """One grasp with its provenance: where it came from, and where it went."""
    with _client(url, key) as client:
        g = client.grasp(grasp_id, provenance=True)
    if as_json:
        _print_json(g)
        return
    out.print(_table(f"grasp {g.id}", GRASP_COLUMNS, _grasp_rows([g])))
    contacts = "; ".join(f"face {c.face} {_vec(c.barycentric)}" for c in g.contacts)
    typer.echo(f"center {_vec(g.center)} m, axis {_vec(g.axis)}, contacts {contacts}")
    prov = g.provenance
    if prov is None:
        return
    for title, steps in (
        ("provenance up (to the original)", prov.up),
        ("transferred to", prov.down),
    ):
        if not steps:
            continue
        out.print(
            _table(
                title,
                ("grasp", "mesh", "kind", "robustness", "method", "segments", "lcp", "status"),
                [
                    [
                        s.grasp.id,
                        s.grasp.mesh_id,
                        s.grasp.kind,
                        _fmt(s.grasp.robustness),
                        s.transfer.method,
                        f"{s.transfer.source_segment_id} → {s.transfer.target_segment_id}",
                        _fmt(s.transfer.lcp),
                        s.transfer.status
                        + (f" ({s.transfer.reason})" if s.transfer.reason else ""),
                    ]
                    for s in steps
                ],
            )
        )
    if not prov.up:
        typer.echo("an original grasp")


def _label_out(label: Any, as_json: bool) -> None:
    if as_json:
        _print_json(label)
        return
    where = f"grasp {label.grasp_id}" if label.target == "grasp" else f"cluster {label.cluster_id}"
    typer.echo(
        f"label {label.id} {label.kind} {label.name!r} on {where}; "
        f"propagated to {label.propagated} grasp(s)"
    )


@app.command()
def label(
    grasp_id: Annotated[int, typer.Argument(metavar="GRASP", help="Grasp id.")],
    task: Annotated[str, typer.Argument(help="Task label, e.g. pour.")],
    url: UrlOpt = None,
    key: KeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Label a grasp with a task; every grasp of its lineage carries it."""
    with _client(url, key) as client:
        created = client.label_grasp(grasp_id, task)
    _label_out(created, as_json)


@app.command("label-cluster")
def label_cluster(
    cluster_id: Annotated[int, typer.Argument(metavar="CLUSTER", help="Cluster id.")],
    affordance: Annotated[str, typer.Argument(help="Affordance label, e.g. handle.")],
    url: UrlOpt = None,
    key: KeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Label a cluster with an affordance; the grasps on its segments carry it."""
    with _client(url, key) as client:
        created = client.label_cluster(cluster_id, affordance)
    _label_out(created, as_json)


@app.command()
def unlabel(
    label_id: Annotated[int, typer.Argument(metavar="LABEL_ID", help="Label id.")],
    url: UrlOpt = None,
    key: KeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Remove a direct label and everything it propagated."""
    with _client(url, key) as client:
        client.remove_label(label_id)
    if as_json:
        _print_json({"removed": label_id})
    else:
        typer.echo(f"label {label_id} removed")


@app.command()
def jobs(
    status: Annotated[
        str | None, typer.Option(help="queued, running, succeeded, failed or cancelled.")
    ] = None,
    kind: Annotated[str | None, typer.Option(help="Only this job kind.")] = None,
    category: Annotated[int | None, typer.Option(help="Only this category's jobs.")] = None,
    limit: Annotated[int, typer.Option(help="At most this many, newest first.")] = 50,
    url: UrlOpt = None,
    key: KeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """List jobs, newest first."""
    with _client(url, key) as client:
        page = client.jobs(status=status, kind=kind, category=category, limit=limit)
    if as_json:
        _print_json(page)
        return
    out.print(_table("jobs", JOB_COLUMNS, _job_rows(page.items)))


@app.command()
def job(
    job_id: Annotated[int, typer.Argument(metavar="ID", help="Job id.")],
    wait: Annotated[bool, typer.Option("--wait", help="Follow it until it finishes.")] = False,
    url: UrlOpt = None,
    key: KeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """A job's status, progress and result; --wait follows it (exit 1 if it fails)."""
    with _client(url, key) as client:
        state = _follow(client, [job_id])[0] if wait else client.job(job_id)
    if as_json:
        _print_json(state)
    else:
        out.print(_table(f"job {state.id}", JOB_COLUMNS, _job_rows([state])))
        if state.result:
            typer.echo("result: " + json.dumps(state.result))
    if wait and state.status != "succeeded":
        raise typer.Exit(1)


@app.command()
def cancel(
    job_id: Annotated[int, typer.Argument(metavar="ID", help="Job id.")],
    url: UrlOpt = None,
    key: KeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Cancel a queued or running job (a running one's process is killed)."""
    with _client(url, key) as client:
        state = client.cancel_job(job_id)
    if as_json:
        _print_json(state)
    else:
        typer.echo(f"job {state.id} ({state.kind}) {state.status}")


@app.command()
def process(
    category: CategoryArg,
    force: Annotated[
        bool,
        typer.Option("--force", help="Re-segment a ready category (deletes transferred grasps)."),
    ] = False,
    wait: WaitOpt = False,
    wait_for: WaitForOpt = None,
    url: UrlOpt = None,
    key: KeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Queue a category's segmentation again: after it failed or was cancelled (or, with
    --force, on a ready one); --wait follows it (exit 1 if it fails), --wait-for STAGE
    waits until that stage is done (aligned: the alignment job it queues too)."""
    _check_stage(wait_for)
    with _client(url, key) as client:
        cat = client.category(category)
        state = client.process_category(cat.id, force=force)
        final = _follow(client, [state.id])[0] if wait else state
        staged, stage_error = (None, None)
        if final.status == "succeeded" or not wait:
            staged, stage_error = _wait_stage(client, cat.id, wait_for, wait)
    if as_json:
        _print_json(final)
    else:
        typer.echo(
            f"category {cat.name} (id {cat.id}): job {final.id} ({final.kind}) {final.status}"
        )
        _report_stages(staged, stage_error)
    if (wait and final.status != "succeeded") or stage_error is not None:
        raise typer.Exit(1)


@app.command()
def view(
    category: Annotated[str, typer.Argument(help="Category name or id.")],
    url: UrlOpt = None,
    key: KeyOpt = None,
    host: Annotated[str, typer.Option(help="Interface the viewer listens on.")] = "127.0.0.1",
    port: Annotated[
        int, typer.Option(help="The viewer's port (the next free one when it is taken).")
    ] = 8080,
    log_level: Annotated[str, typer.Option(help="Log level of the viewer's messages.")] = "info",
) -> None:
    """Open an interactive 3D view of a category in the browser, until Ctrl-C.

    Faces coloured by cluster, segment boundaries, grippers coloured by robustness;
    filters; click a gripper for its record and provenance. Reads everything from the
    service at --url; needs the viewer extra (pip install 'segxfer[viewer]').
    """
    try:
        from segxferd.viewer import Viewer
    except ModuleNotFoundError as exc:
        if exc.name != "viser":
            raise
        raise _fail("the viewer needs viser: pip install 'segxfer[viewer]'") from exc
    _log_to_stderr(log_level)
    with _client(url, key) as client:
        found = _resolve_category(client, category, create=False, params=None)
        viewer = Viewer(client, found.id, host=host, port=port)
        _note(f"segxfer: category {found.name!r} at {viewer.url} (Ctrl-C stops)")
        viewer.serve_forever()


EXPORT_SUFFIXES = {
    "jsonl": ".jsonl",
    "acronym": ".acronym.zip",
    "glb": ".glb.zip",
    "graspnet": ".graspnet.zip",
}


@app.command("export")
def export_cmd(
    category: Annotated[str, typer.Argument(help="Category name or id.")],
    format: Annotated[
        str, typer.Option("--format", "-f", help="jsonl, acronym, glb or graspnet.")
    ] = "jsonl",
    output: Annotated[
        Path | None,
        typer.Option("--output", "-o", help="File to write (default: <category><suffix>)."),
    ] = None,
    url: UrlOpt = None,
    key: KeyOpt = None,
) -> None:
    """Export a category: JSON Lines (every grasp, labels, provenance; re-importable), or
    a zip of ACRONYM HDF5, GLB or GraspNet .npy files, one per mesh, with a manifest."""
    if format not in EXPORT_SUFFIXES:
        raise _fail(f"--format must be one of {', '.join(EXPORT_SUFFIXES)}, got {format!r}")
    with _client(url, key) as client:
        cat = _resolve_category(client, category, False, None)
        dest = output or Path(f"{cat.name}{EXPORT_SUFFIXES[format]}")
        client.export(cat.id, dest, format)
    typer.echo(f"wrote {dest} ({dest.stat().st_size} bytes, {format})")


@app.command("import")
def import_cmd(
    file: Annotated[Path, typer.Argument(help="A JSON Lines export, or an ACRONYM .h5 file.")],
    format: Annotated[
        str,
        typer.Option("--format", "-f", help="jsonl (a category) or acronym (grasps onto --mesh)."),
    ] = "jsonl",
    name: Annotated[
        str | None, typer.Option(help="jsonl: the new category's name (default: the exported).")
    ] = None,
    mesh: Annotated[int | None, typer.Option(help="acronym: the mesh id to add them to.")] = None,
    tcp_offset: Annotated[
        float | None,
        typer.Option(help="acronym: metres along each pose's z to the fingertips' middle."),
    ] = None,
    all_grasps: Annotated[
        bool, typer.Option("--all", help="acronym: also grasps that failed in simulation.")
    ] = False,
    propagate: Annotated[
        bool, typer.Option("--propagate", help="acronym: transfer them to the category.")
    ] = False,
    wait: WaitOpt = False,
    url: UrlOpt = None,
    key: KeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Import a category from its JSON Lines export, or ACRONYM-style grasps onto a mesh
    (kind imported)."""
    if not file.is_file():
        raise _fail(f"{file}: no such file")
    if format not in ("jsonl", "acronym"):
        raise _fail(f"--format must be jsonl or acronym, got {format!r}")
    if format == "acronym" and mesh is None:
        raise _fail("--format acronym needs --mesh ID (the mesh the grasps are on)")
    with _client(url, key) as client:
        if format == "jsonl":
            result: Any = client.import_category(file, name=name)
            message = (
                f"category {result.category.name!r} (id {result.category.id}): "
                f"{len(result.mesh_ids)} meshes, {result.grasps} grasps, {result.transfers} "
                f"transfers, {result.labels} task labels"
                + (
                    f"; {result.cluster_labels_skipped} cluster labels not restored (label "
                    "the clusters again once segmented)"
                    if result.cluster_labels_skipped
                    else ""
                )
                + (
                    f"; {result.cluster_labels_pending} cluster labels restored by the "
                    "segmentation job when it reproduces the exported clusters"
                    if result.cluster_labels_pending
                    else ""
                )
            )
        else:
            result = client.import_grasps(
                mesh,
                file,
                tcp_offset=tcp_offset,
                successful_only=not all_grasps,
                propagate=propagate,
            )
            skipped = sum(result.skipped.values())
            message = (
                f"mesh {mesh}: {len(result.grasp_ids)} of {result.read} grasps imported "
                f"({result.unsuccessful} failed in simulation, {skipped} did not close on "
                f"the mesh: {result.skipped or 'none'})"
            )
        finals = _follow(client, [j.id for j in result.jobs]) if wait and result.jobs else []
    if as_json:
        _print_json(result)
    else:
        typer.echo(message)
        if result.jobs and not wait:
            typer.echo("queued: " + ", ".join(f"job {j.id} ({j.kind})" for j in result.jobs))
        _report_jobs(finals, as_json)
    if any(j.status != "succeeded" for j in finals):
        raise typer.Exit(1)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The Python client and the service verbs of the command line, against the real app
(TestClient on a SQLite file) with the queued jobs run by a worker in the test."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import typer
from fastapi.testclient import TestClient
from typer.testing import CliRunner

import segxferd.cli as cli
from segxfer.datasets.synthetic import make_category
from segxferd.client import ApiError, Client, Conflict, JobFailed, NotFound
from segxferd.demo import demo_files
from segxferd.service import create_service, make_worker
from segxferd.settings import Settings

runner = CliRunner()


@pytest.fixture(scope="module")
def mugs() -> list[tuple[str, bytes]]:
    return demo_files(2)


@pytest.fixture
def settings(tmp_path) -> Settings:
    return Settings(data_dir=tmp_path, database_url=f"sqlite:///{tmp_path}/db.sqlite")


@pytest.fixture
def service(settings):
    app = create_service(settings, worker=False)
    with TestClient(app) as http:
        yield app, Client(http=http)


def _run_jobs(app, settings, n: int) -> int:
    return make_worker(app.state.factory, settings).run(max_jobs=n)


def _handle_grasps(n: int = 3) -> list[dict]:
    """Grasps across the handle wall of demo mug 0 (the same synthetic mug as demo_files)."""
    shape = make_category("mug", 1, seed=0, target_faces=1500)[0]
    tm = shape.to_trimesh()
    faces = np.nonzero(shape.labels == 1)[0][::40][:n]
    return [
        {
            "center": tm.triangles_center[f] - 0.003 * tm.face_normals[f],  # numpy is fine
            "axis": -tm.face_normals[f],
        }
        for f in faces
    ]


def test_client_round_trip(service, settings, mugs):
    app, api = service
    assert api.health() == {"status": "ok"}
    assert api.ready()["status"] == "ready"

    cat = api.create_category("mugs", {"seed": 0, "robustness": {"n_samples": 10}})
    assert cat.name == "mugs" and cat.params["seed"] == 0
    with pytest.raises(Conflict) as taken:
        api.create_category("mugs")
    assert taken.value.status == 409 and "mugs" in taken.value.detail
    assert [c.id for c in api.categories()] == [cat.id]

    up = api.upload(cat.id, mugs)
    assert [m.name for m in up.meshes] == [name for name, _ in mugs]
    assert all(m.created for m in up.meshes)
    assert [j.kind for j in up.jobs] == ["segment_category"]
    job = up.jobs[0]
    assert job.status == "queued"

    listed = api.meshes(cat.id)
    assert [m.id for m in listed] == [m.id for m in up.meshes]
    assert api.mesh(listed[0].id).sha256 == listed[0].sha256
    assert api.download(listed[0].id) == mugs[0][1]
    again = api.upload(cat.id, [mugs[1]])  # idempotent: same file, no new job
    assert not again.meshes[0].created and again.meshes[0].id == up.meshes[1].id

    page = api.jobs(status="queued")
    assert [(j.id, j.kind) for j in page.items] == [(job.id, "segment_category")]
    assert api.jobs(kind="segment_category", category=cat.id).items[0].id == job.id

    with pytest.raises(NotFound) as missing:
        api.mesh(9999)
    e = missing.value
    assert isinstance(e, ApiError)
    assert e.status == 404 and e.slug == "not-found" and e.title == "Not Found"
    assert e.type.endswith("/not-found") and "9999" in e.detail
    assert e.body["instance"] == "/v1/meshes/9999"
    with pytest.raises(Conflict):  # not segmented yet
        api.segments(listed[0].id)
    with pytest.raises(ApiError) as bad:
        api.upload(cat.id, [("broken.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")])
    assert bad.value.status == 422 and bad.value.body.get("file") == "broken.off"

    assert _run_jobs(app, settings, 2) == 2  # segment_category, then its align_category
    seen = []
    done = api.wait(job, timeout=10, poll=0.01, on_progress=seen.append)
    assert done.status == "succeeded" and seen[-1].status == "succeeded"
    assert done.result["meshes"] == 2
    segments = api.segments(listed[0].id)
    assert len(segments) >= 2 and all(s.cluster_id is not None for s in segments)
    seg = api.segmentation(listed[0].id)
    assert len(seg.labels) == listed[0].n_faces and seg.n_segments == len(segments)
    clusters = api.clusters(cat.id)
    assert clusters and {s.id for s in segments} <= {i for c in clusters for i in c.segment_ids}
    assert api.category(cat.id).status == "ready"

    # grasps: add with a task label, propagate, query, provenance, labels
    added = api.add_grasps(listed[0].id, _handle_grasps(3), labels=["pour"])
    assert len(added.grasps) == 3 and added.job is not None
    assert _run_jobs(app, settings, 1) == 1
    assert api.wait(added.job, timeout=10, poll=0.01).result["succeeded"] >= 1
    source = added.grasps[0].id
    detail = api.grasp(source)
    assert detail.labels == ["pour"] and detail.provenance.up == []
    down = detail.provenance.down
    assert down and all(s.grasp.kind == "transferred" and s.grasp.root_id == source for s in down)
    assert api.grasp(down[0].grasp.id).provenance.up[0].grasp.id == source
    assert api.grasp(source, provenance=False).provenance is None
    assert {t.source_grasp_id for t in api.grasp_transfers(source)} == {source}

    everything = list(api.iter_grasps(category_id=cat.id, label="pour", limit=2, labels=True))
    assert len(everything) == 3 + sum(
        t.status == "succeeded" for a in added.grasps for t in api.grasp_transfers(a.id)
    )
    assert len({g.id for g in everything}) == len(everything)
    first = api.grasps(mesh_id=listed[0].id, label="pour", limit=2)
    assert len(first.items) == 2 and first.next_cursor is not None
    rs = [g.robustness for g in api.iter_grasps(mesh_id=listed[0].id)]
    assert rs == sorted(rs, reverse=True)  # best first
    with pytest.raises(ValueError):
        api.grasps()

    lab = api.label_grasp(source, "hand over")
    assert lab.name == "hand over" and lab.direct and lab.propagated == len(down)
    assert "hand over" in {x.name for x in api.grasp_labels(down[0].grasp.id)}
    assert api.labels(name="hand over").items[0].id == lab.id
    aff = api.label_cluster(clusters[0].id, "body")
    assert aff.kind == "affordance" and api.cluster_labels(clusters[0].id)[0].id == aff.id
    api.remove_label(lab.id)
    assert "hand over" not in {x.name for x in api.grasp_labels(down[0].grasp.id)}
    with pytest.raises(NotFound):
        api.remove_label(lab.id)


def test_cancel_and_wait_outcomes(service, mugs):
    _, api = service
    cat = api.create_category("to-cancel")
    job = api.upload(cat.id, mugs[:1]).jobs[0]
    with pytest.raises(TimeoutError):
        api.wait(job, timeout=0.05, poll=0.01)
    cancelled = api.cancel_job(job)
    assert cancelled.id == job.id and cancelled.status == "cancelled"
    with pytest.raises(JobFailed) as failed:
        api.wait(job.id, timeout=1)
    assert failed.value.job.status == "cancelled"
    with pytest.raises(Conflict) as twice:
        api.cancel_job(job.id)
    assert twice.value.slug == "job-finished"


def test_client_speaks_http_errors_without_problem_bodies():
    import httpx

    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(502, text="bad gateway from a proxy")

    http = httpx.Client(base_url="http://svc", transport=httpx.MockTransport(handler))
    with Client(http=http) as api, pytest.raises(ApiError) as exc:
        api.health()
    assert exc.value.status == 502 and exc.value.detail == "bad gateway from a proxy"
    assert exc.value.type == "about:blank"


# --------------------------------------------------------------------------- CLI


def test_help_lists_library_and_service_verbs():
    result = runner.invoke(cli.app, ["--help"])
    assert result.exit_code == 0, result.output
    for verb in ("segment", "demo", "experiment", "serve", "worker", "upload", "grasps", "db"):
        assert verb in result.output
    assert runner.invoke(cli.app, ["--version"]).output.startswith("segxfer ")
    demo = runner.invoke(cli.app, ["demo", "--help"])
    assert demo.exit_code == 0 and "--kind" in demo.output
    assert runner.invoke(cli.app, ["serve", "--help"]).exit_code == 0


@pytest.fixture
def cli_service(service, monkeypatch):
    app, api = service
    monkeypatch.setattr(cli, "make_client", lambda url: api)
    return app, api


def test_cli_upload_jobs_and_queries(cli_service, settings, mugs, tmp_path):
    app, api = cli_service
    paths = []
    for name, data in mugs:
        (tmp_path / name).write_bytes(data)
        paths.append(str(tmp_path / name))

    result = runner.invoke(cli.app, ["upload", "cups", *paths, "--params", '{"seed": 1}', "--json"])
    assert result.exit_code == 0, result.output
    body = json.loads(result.stdout)
    assert [m["name"] for m in body["meshes"]] == [name for name, _ in mugs]
    assert api.categories()[0].name == "cups" and api.categories()[0].params == {"seed": 1}

    result = runner.invoke(cli.app, ["jobs", "--json"])
    assert result.exit_code == 0, result.output
    assert [(j["kind"], j["status"]) for j in json.loads(result.stdout)["items"]] == [
        ("segment_category", "queued")
    ]
    assert "segment_category" in runner.invoke(cli.app, ["jobs"]).output
    table = runner.invoke(cli.app, ["categories"])
    assert table.exit_code == 0 and "cups" in table.output

    # the category by name again, no new job; --no-create on a missing one fails
    again = runner.invoke(cli.app, ["upload", "cups", paths[0]])
    assert again.exit_code == 0 and "nothing to do" in again.output
    missing = runner.invoke(cli.app, ["upload", "nope", paths[0], "--no-create"])
    assert missing.exit_code == 1 and "nope" in missing.output

    job_id = body["jobs"][0]["id"]
    assert _run_jobs(app, settings, 1) == 1
    waited = runner.invoke(cli.app, ["job", str(job_id), "--wait", "--json"])
    assert waited.exit_code == 0, waited.output
    assert json.loads(waited.stdout)["status"] == "succeeded"

    # clusters: what the API says, with each cluster's median share of its meshes' area
    # (a mug's handle is a small share, its body most of it)
    category_id = api.categories()[0].id
    listed = runner.invoke(cli.app, ["clusters", str(category_id), "--json"])
    assert listed.exit_code == 0, listed.output
    rows = {r["id"]: r for r in json.loads(listed.stdout)}
    segments = {s.id: s for m in api.meshes(category_id) for s in api.segments(m.id)}
    area = {
        m: sum(s.area for s in segments.values() if s.mesh_id == m)
        for m in {s.mesh_id for s in segments.values()}
    }
    for c in api.clusters(category_id):
        members = [segments[i] for i in c.segment_ids]
        shares = sorted(s.area / area[s.mesh_id] for s in members)
        assert rows[c.id]["segments"] == len(members)
        assert rows[c.id]["meshes"] == len({s.mesh_id for s in members})
        assert rows[c.id]["area_share"] == pytest.approx(shares[len(shares) // 2])
    assert min(r["area_share"] for r in rows.values()) < 0.3
    assert max(r["area_share"] for r in rows.values()) > 0.7
    table = runner.invoke(cli.app, ["clusters", str(category_id)])
    assert table.exit_code == 0 and "area share" in table.output

    mesh = body["meshes"][0]["id"]
    added = api.add_grasps(mesh, _handle_grasps(1), propagate=False)
    gid = added.grasps[0].id
    listed = runner.invoke(cli.app, ["grasps", str(mesh), "--kind", "human", "--json"])
    assert [g["id"] for g in json.loads(listed.stdout)["items"]] == [gid]
    labelled = runner.invoke(cli.app, ["label", str(gid), "pour", "--json"])
    assert labelled.exit_code == 0, labelled.output
    label_id = json.loads(labelled.stdout)["id"]
    shown = runner.invoke(cli.app, ["grasp", str(gid)])
    assert shown.exit_code == 0 and "pour" in shown.output and "an original grasp" in shown.output
    assert runner.invoke(cli.app, ["unlabel", str(label_id)]).exit_code == 0

    # errors: the problem's detail, exit 1
    gone = runner.invoke(cli.app, ["job", "4242"])
    assert gone.exit_code == 1 and "job 4242 not found" in gone.output
    done = runner.invoke(cli.app, ["cancel", str(job_id)])
    assert done.exit_code == 1 and "already succeeded" in done.output


def test_cli_worker_and_db_upgrade(settings, mugs, monkeypatch, tmp_path):
    monkeypatch.setenv("SEGXFER_DATABASE_URL", settings.database_url)
    result = runner.invoke(cli.app, ["db", "upgrade"])
    assert result.exit_code == 0, result.output
    app = create_service(settings, worker=False)
    with TestClient(app) as http:
        api = Client(http=http)
        job = api.upload(api.create_category("w").id, mugs).jobs[0]
        result = runner.invoke(
            cli.app, ["worker", "--max-jobs", "1", "--kinds", "segment_category"]
        )
        assert result.exit_code == 0, result.output
        assert "1 job(s) processed" in result.output
        assert api.job(job).status == "succeeded"
    unknown = runner.invoke(cli.app, ["worker", "--max-jobs", "1", "--kinds", "segment,add_mesh"])
    assert unknown.exit_code == 2 and "unknown job kind 'segment'" in unknown.output


def test_serve_and_worker_log_the_service_messages_to_stderr(monkeypatch, capsys):
    import io
    import logging

    saved = {
        n: (
            logging.getLogger(n).level,
            list(logging.getLogger(n).handlers),
            logging.getLogger(n).propagate,
        )
        for n in ("segxfer", "segxferd")
    }
    root = logging.getLogger()
    basic = logging.StreamHandler(sys.stderr)  # what the CLI's basicConfig puts on root
    root.addHandler(basic)
    try:
        cli._log_to_stderr("warning")
        cli._log_to_stderr("warning")  # twice: still one handler
        for name in ("segxfer", "segxferd"):
            logger = logging.getLogger(name)
            assert logger.level == logging.WARNING
            assert sum(getattr(h, "_segxfer_cli", False) for h in logger.handlers) == 1
        cli._log_to_stderr("trace")
        assert logging.getLogger("segxferd").level == logging.DEBUG
        with pytest.raises(typer.BadParameter, match="loud"):
            cli._log_to_stderr("loud")
        capsys.readouterr()
        logging.getLogger("segxferd.store.db").info("upgrading, once")
        assert capsys.readouterr().err.count("upgrading, once") == 1  # not the root's too
        later = io.StringIO()  # stderr replaced after the handler was made (CliRunner)
        monkeypatch.setattr(sys, "stderr", later)
        logging.getLogger("segxfer.transfer").warning("to the stderr of now")
        assert "WARNING   segxfer.transfer: to the stderr of now" in later.getvalue()
    finally:
        root.removeHandler(basic)
        for name, (level, handlers, propagate) in saved.items():
            logger = logging.getLogger(name)
            logger.setLevel(level)
            logger.handlers[:] = handlers
            logger.propagate = propagate


def _worker_thread(app, settings, kinds: list[str]):
    """A real worker for ``kinds`` in a thread; returns its stop function."""
    import threading

    worker = make_worker(app.state.factory, settings, kinds=kinds, poll_interval=0.05)
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, kwargs={"stop_event": stop}, daemon=True)
    thread.start()

    def halt() -> None:
        stop.set()
        thread.join(60)

    return halt


def test_cli_wait_follows_the_jobs_and_wait_for_a_stage(cli_service, settings, mugs, tmp_path):
    """--wait returns once the category takes grasps and says its alignment is still
    pending; --wait-for aligned waits for the alignment job too."""
    app, api = cli_service
    paths = []
    for name, data in mugs:
        (tmp_path / name).write_bytes(data)
        paths.append(str(tmp_path / name))
    bad = runner.invoke(cli.app, ["upload", "cups", paths[0], "--wait-for", "soon"])
    assert bad.exit_code == 1 and "segmented, clustered, aligned" in bad.output
    assert api.categories() == []  # refused before anything was sent

    # a worker for everything but the alignment: it stays queued
    halt = _worker_thread(app, settings, ["segment_category", "add_mesh", "sample_grasps"])
    try:
        result = runner.invoke(cli.app, ["upload", "cups", *paths, "--wait"])
    finally:
        halt()
    assert result.exit_code == 0, result.output
    cat = api.categories()[0]
    align = cat.stages.aligned
    assert cat.status == "ready" and cat.stages.clustered.state == "done"
    assert align.state == "queued"
    assert f"aligned queued (job {align.job_id}, 0 %)" in result.output
    assert "ready for grasps" in result.output
    table = runner.invoke(cli.app, ["categories"])
    assert "queued (job" in table.output

    # --wait-for a stage already done returns at once
    done = runner.invoke(cli.app, ["process", str(cat.id), "--wait-for", "clustered"])
    assert done.exit_code == 1 and "already ready" in done.output  # process refuses
    again = runner.invoke(cli.app, ["upload", "cups", paths[0], "--wait-for", "clustered"])
    assert again.exit_code == 0 and "nothing to do" in again.output

    # --wait-for aligned: waits until the alignment job ran
    halt = _worker_thread(app, settings, ["align_category"])
    try:
        result = runner.invoke(
            cli.app, ["upload", "cups", paths[0], "--wait-for", "aligned", "--json"]
        )
    finally:
        halt()
    assert result.exit_code == 0, result.output
    body = json.loads(result.stdout)
    assert body["category"]["stages"]["aligned"] == {
        "state": "done",
        "job_id": align.job_id,
        "progress": 1.0,
    }
    assert api.job(align.job_id).status == "succeeded"


def test_wait_for_stage_refuses_what_will_never_happen(service, settings, mugs):
    from segxferd.client import StageFailed

    _, api = service
    cat = api.create_category("mugs")
    with pytest.raises(ValueError, match="stage must be one of"):
        api.wait_for_stage(cat.id, "soon")
    with pytest.raises(StageFailed, match="segmented not started, and no job is queued"):
        api.wait_for_stage(cat.id, "segmented")  # no mesh, no job: it never would be
    up = api.upload(cat.id, mugs)
    with pytest.raises(TimeoutError, match=r"aligned still not_started after 0\.2 s"):
        api.wait_for_stage(cat.id, "aligned", timeout=0.2, poll=0.05)  # no worker here
    api.cancel_job(up.jobs[0])
    with pytest.raises(StageFailed, match=r"clustered cancelled \(job") as failed:
        api.wait_for_stage(cat.id, "clustered", poll=0.05)
    assert failed.value.category.stages.segmented.job_id == up.jobs[0].id

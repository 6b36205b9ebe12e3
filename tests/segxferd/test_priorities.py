"""Interactive before bulk, through the API and the real worker (a child process per
job, :func:`segxferd.service.make_worker`), on SQLite and Postgres: the stages ``GET
/v1/categories/{id}`` reports as the jobs run one at a time, and a sampling job queued
after the category's alignment job runs before it."""

from __future__ import annotations

from fastapi.testclient import TestClient

from segxferd.service import make_worker
from tests.segxferd._apihelpers import mug_off

pytest_plugins = ["tests.segxferd._db", "tests.segxferd._api"]


def _stages(api: TestClient, cat: int) -> dict[str, tuple[str, int | None]]:
    body = api.get(f"/v1/categories/{cat}").json()
    return {name: (s["state"], s["job_id"]) for name, s in body["stages"].items()}


def _job(api: TestClient, job_id: int) -> dict:
    return api.get(f"/v1/jobs/{job_id}").json()


def test_stages_follow_the_jobs_and_sampling_runs_before_alignment(api: TestClient) -> None:
    cat = api.post("/v1/categories", json={"name": "mugs", "params": {"seed": 0}}).json()["id"]
    assert _stages(api, cat) == {
        "segmented": ("not_started", None),
        "clustered": ("not_started", None),
        "aligned": ("not_started", None),
    }
    files = [("files", (n, d, "application/octet-stream")) for n, d in mug_off(3)]
    upload = api.post(f"/v1/categories/{cat}/meshes", files=files).json()
    seg = upload["jobs"][0]
    assert (seg["kind"], seg["priority"]) == ("segment_category", "bulk")
    assert _stages(api, cat) == {
        "segmented": ("queued", seg["id"]),
        "clustered": ("queued", seg["id"]),
        "aligned": ("not_started", None),
    }
    worker = make_worker(api.app.state.factory, api.app.state.settings, poll_interval=0.01)

    assert worker.run_once()  # segment_category, which queues align_category
    body = api.get(f"/v1/categories/{cat}").json()
    align = body["stages"]["aligned"]
    assert body["status"] == "ready"
    assert body["stages"]["segmented"] == {"state": "done", "job_id": seg["id"], "progress": 1.0}
    assert body["stages"]["clustered"]["state"] == "done"
    assert align["state"] == "queued" and align["job_id"] > seg["id"]
    assert _job(api, align["job_id"])["priority"] == "bulk"

    mesh = upload["meshes"][0]["id"]
    sample = api.post(f"/v1/meshes/{mesh}/grasps/sample", json={"n": 2, "propagate": False})
    assert sample.status_code == 202, sample.text
    sample = sample.json()
    assert sample["priority"] == "interactive" and sample["id"] > align["job_id"]
    assert worker.run_once()  # the newer, interactive job first
    assert _job(api, sample["id"])["status"] == "succeeded"
    assert _stages(api, cat)["aligned"] == ("queued", align["job_id"])

    assert worker.run_once()  # then the alignment
    assert _job(api, align["job_id"])["status"] == "succeeded"
    assert _stages(api, cat) == {
        "segmented": ("done", seg["id"]),
        "clustered": ("done", seg["id"]),
        "aligned": ("done", align["job_id"]),
    }
    assert not worker.run_once()

    # one more mug in the processed category: add_mesh segments it; until then
    # the category's segmentation is not complete
    files = [("files", (n, d, "application/octet-stream")) for n, d in mug_off(4)[3:]]
    added = api.post(f"/v1/categories/{cat}/meshes", files=files).json()["jobs"][0]
    assert added["kind"] == "add_mesh"
    assert _stages(api, cat) == {
        "segmented": ("queued", added["id"]),
        "clustered": ("queued", added["id"]),
        "aligned": ("not_started", None),
    }
    assert worker.run_once()
    assert _stages(api, cat) == {
        "segmented": ("done", added["id"]),
        "clustered": ("done", added["id"]),
        "aligned": ("done", align["job_id"]),
    }

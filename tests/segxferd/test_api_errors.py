"""How the API answers errors: every :class:`segxferd.errors.ServiceError` with its own
status and problem type, and anything else (a built-in ``KeyError`` or ``LookupError``,
a library or database error no route converted) as a 500, never as a 4xx."""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.exc import IntegrityError

from segxfer.errors import MeshError
from segxferd import errors
from segxferd.api.app import create_app
from tests.segxferd._apihelpers import make_settings

PROBLEM = "application/problem+json"

#: One instance of every concrete service error, with the status and slug it answers.
CASES: list[tuple[errors.ServiceError, int, str]] = [
    (errors.CategoryNotFoundError(7), 404, "not-found"),
    (errors.MeshNotFoundError(7), 404, "not-found"),
    (errors.GraspNotFoundError(7), 404, "not-found"),
    (errors.ClusterNotFoundError(7), 404, "not-found"),
    (errors.LabelNotFoundError(7), 404, "not-found"),
    (errors.JobNotFoundError(7), 404, "not-found"),
    (errors.ReferenceNotFoundError(7, 3), 404, "not-found"),
    (errors.CategoryNotReadyError("category 7 is pending, not ready", "pending"), 409, "not-ready"),
    (errors.ReferenceMismatchError("category 7: eta_r differs"), 409, "reference-mismatch"),
    (errors.PropagatedLabelError(8, 7), 409, "propagated-label"),
    (errors.CursorError("cursor 'x' is not a cursor of this list"), 422, "invalid-cursor"),
    (errors.CategoryParamsError("seed", "must be >= 0"), 422, "invalid-params"),
    (errors.GraspInputError("axis", "not a unit vector", 2), 422, "invalid-grasp"),
    (errors.UploadSizeError("units", "must be one of mm, cm, m, in"), 422, "invalid-upload-size"),
    (errors.LabelError("label name must not be empty"), 422, "invalid-label"),
    (errors.CategoryExistsError("mugs"), 409, "conflict"),
    (errors.NotSegmentedError(7), 409, "not-segmented"),
    (errors.JobFinishedError(7, "succeeded"), 409, "job-finished"),
    (errors.SegmentationQueuedError(3, 7), 409, "segmentation-queued"),
    (
        errors.NothingToProcessError("category 3 has no meshes to segment"),
        409,
        "nothing-to-process",
    ),
    (errors.TransferredGraspError(9, 8, 7), 422, "transferred-grasp"),
    (errors.InvalidMeshError("a.off: not a mesh", file="a.off"), 422, "invalid-mesh"),
    (errors.InvalidArchiveError("a.zip: unreadable", file="a.zip"), 422, "invalid-archive"),
    (errors.InvalidFileNameError("a\x00.off: NUL", file="a\x00.off"), 422, "invalid-file-name"),
    (errors.EmptyUploadError("the upload holds no mesh files"), 422, "empty-upload"),
    (errors.UnsafeArchiveError("a.zip: '..'", file="a.zip/../x"), 400, "unsafe-archive"),
    (errors.TooLargeError("a.off: over the limit", file="a.off"), 413, "too-large"),
    (errors.TooManyFilesError("more than 2 mesh files"), 413, "too-many-files"),
    (errors.TooManyFacesError("a.off: 9 faces", file="a.off"), 413, "too-many-faces"),
    (errors.UnsupportedFileTypeError("a.doc: no", file="a.doc"), 415, "unsupported-file-type"),
    (errors.DatabaseNotReadyError("database unreachable"), 503, "not-ready"),
    (errors.ParserUnavailableError("the parser cannot start"), 503, "parser-unavailable"),
    (errors.ExportTooLargeError(7, 300, 200), 413, "export-too-large"),
    (errors.NotAnExportError(7, "segment_category"), 404, "not-an-export"),
    (errors.ExportNotReadyError(7, "running"), 409, "export-not-ready"),
    (errors.ImportFormatError("line 3.kind", "not a grasp kind"), 422, "invalid-import"),
    (errors.BackupError("b.tar: no manifest.json"), 422, "invalid-backup"),
    (errors.BackupToolMissingError("pg_dump"), 422, "backup-tool-missing"),
    (errors.RestoreRefusedError("the target database holds rows"), 409, "restore-refused"),
    (errors.AuthenticationError("invalid API key", invalid_token=True), 401, "unauthorized"),
    (errors.ScopeError("write", "0123456789ab", "read"), 403, "insufficient-scope"),
    (errors.CrossOriginError("https://evil.example"), 403, "cross-origin"),
    (errors.ApiKeyError("scope: 'root' is not one of read, write, admin"), 422, "invalid-api-key"),
    (errors.ApiKeyNotFoundError("0123456789ab"), 404, "api-key-not-found"),
]

#: Errors no handler answers as a 4xx: a route that meets one did not expect it.
UNCONVERTED: dict[str, Exception] = {
    "KeyError": KeyError("robustness"),
    "LookupError": LookupError("robustness"),
    "ValueError": ValueError("robustness"),
    "MeshError": MeshError("robustness.off", "the stored mesh no longer loads"),
    "IntegrityError": IntegrityError("INSERT robustness", {}, Exception("NOT NULL")),
}

FAMILIES = (
    errors.NotFound,
    errors.Conflict,
    errors.Invalid,
    errors.Unavailable,
    errors.Unauthorized,
    errors.Forbidden,
)


def _concrete(cls: type) -> set[type]:
    out = set()
    for sub in cls.__subclasses__():
        out |= _concrete(sub)
        public = sub.__module__ == errors.__name__ and not sub.__name__.startswith("_")
        if public and sub not in FAMILIES:
            out.add(sub)
    return out


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> FastAPI:
    """The real app (its middleware and handlers) with routes that raise on demand."""
    settings = make_settings(
        tmp_path_factory.mktemp("errors"), max_upload_bytes=1000, max_json_bytes=1000
    )
    app = create_app(settings, migrate=False)

    @app.get("/raise/{index}")
    def raise_case(index: int) -> None:
        raise CASES[index][0]

    @app.get("/raise-other/{name}")
    def raise_other(name: str) -> None:
        raise UNCONVERTED[name]

    return app


@pytest.fixture(scope="module")
def client(app: FastAPI) -> Iterator[TestClient]:
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def test_every_service_error_class_has_a_case() -> None:
    assert _concrete(errors.ServiceError) == {type(e) for e, _, _ in CASES}
    for exc, _, _ in CASES:
        assert not isinstance(exc, LookupError | ValueError | RuntimeError), type(exc)
        assert isinstance(exc, FAMILIES), type(exc)


@pytest.mark.parametrize(
    ("index", "status", "slug"),
    [(i, s, g) for i, (_, s, g) in enumerate(CASES)],
    ids=[type(e).__name__ for e, _, _ in CASES],
)
def test_a_service_error_is_its_status_and_type(client: TestClient, index, status, slug) -> None:
    exc = CASES[index][0]
    resp = client.get(f"/raise/{index}")
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM)
    body = resp.json()
    assert body["type"] == f"https://segxfer.dev/problems/{slug}"
    assert body["status"] == status and body["detail"] == str(exc) and body["title"]
    assert body["instance"] == f"/raise/{index}"
    for key, value in exc.extensions.items():
        assert body[key] == value


def test_extension_members_name_the_field() -> None:
    assert errors.GraspInputError("axis", "bad", 2).extensions == {
        "index": 2,
        "field": "axis",
        "reason": "bad",
    }
    params = errors.CategoryParamsError("transfer.repair", "must be >= 0")
    assert params.field == "transfer.repair" and params.extensions == {
        "field": "params.transfer.repair"
    }
    assert str(params) == "params.transfer.repair: must be >= 0"
    assert errors.GraspNotFoundError(5).grasp_id == 5
    assert str(errors.JobNotFoundError(5)) == "job 5 not found"
    assert errors.CategoryExistsError("mugs").extensions == {"field": "name"}


@pytest.mark.parametrize("name", list(UNCONVERTED))
def test_an_unconverted_error_is_500_not_4xx(client: TestClient, name: str) -> None:
    resp = client.get(f"/raise-other/{name}")
    assert resp.status_code == 500, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM)
    body = resp.json()
    assert body["type"] == "https://segxfer.dev/problems/internal"
    assert "robustness" not in body["detail"]


# --------------------------------------------------------------------------- request ids


def _crash_records(caplog: pytest.LogCaptureFixture) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == "segxferd.api.problems"]


def test_an_unexpected_key_error_is_a_500_logged_with_the_request_id(
    client: TestClient, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.ERROR, logger="segxferd.api.problems")
    resp = client.get("/raise-other/KeyError", headers={"X-Request-ID": "req-42.a:b_c"})
    assert resp.status_code == 500 and resp.headers["content-type"].startswith(PROBLEM)
    body = resp.json()
    assert body["type"] == "https://segxfer.dev/problems/internal"
    assert body["request_id"] == "req-42.a:b_c"
    assert resp.headers.get_list("X-Request-ID") == ["req-42.a:b_c"]
    assert "robustness" not in resp.text  # the key is in the log, not in the answer
    (record,) = _crash_records(caplog)
    assert record.levelno == logging.ERROR and record.request_id == "req-42.a:b_c"
    assert "req-42.a:b_c" in record.getMessage() and "/raise-other/KeyError" in record.getMessage()
    assert record.exc_info is not None and record.exc_info[0] is KeyError


@pytest.mark.parametrize(
    "incoming", [None, "", "has space", "x" * 129, "line\u2028break", "a\tb", 'quote"d']
)
def test_a_missing_or_unsafe_request_id_is_replaced(
    client: TestClient, caplog: pytest.LogCaptureFixture, incoming: str | None
) -> None:
    caplog.set_level(logging.ERROR, logger="segxferd.api.problems")
    headers = {} if incoming is None else {"X-Request-ID": incoming.encode("utf-8")}
    resp = client.get("/raise-other/KeyError", headers=headers)
    rid = resp.json()["request_id"]
    assert re.fullmatch("[0-9a-f]{32}", rid) and resp.headers["X-Request-ID"] == rid
    assert [r.request_id for r in _crash_records(caplog)] == [rid]


def test_every_response_carries_a_request_id(client: TestClient) -> None:
    ok = client.get("/healthz", headers={"X-Request-ID": "abc"})
    assert ok.status_code == 200 and ok.headers.get_list("X-Request-ID") == ["abc"]
    missing = client.get("/raise/0")  # a service error: no request_id member, but the header
    assert missing.status_code == 404 and "request_id" not in missing.json()
    assert re.fullmatch("[0-9a-f]{32}", missing.headers["X-Request-ID"])
    assert client.get("/nowhere").headers["X-Request-ID"]
    too_big = client.post("/v1/categories", content=b"x" * 1001)  # the body limit's 413
    assert too_big.status_code == 413 and too_big.headers["X-Request-ID"]
    ids = {client.get("/healthz").headers["X-Request-ID"] for _ in range(3)}
    assert len(ids) == 3

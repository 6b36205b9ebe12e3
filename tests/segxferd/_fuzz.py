"""schemathesis over the whole API, in process: the driver shared by
``tests/segxferd/test_schemathesis.py`` (bounded) and ``benchmarks/fuzz_api.py``
(longer, SQLite and Postgres).

:func:`seed` fills a database through the API so generated requests reach real rows;
:func:`fuzz` generates ``max_examples`` cases per operation and generation mode, sends
each to the ASGI app and runs every check but :data:`EXCLUDED`, collecting every
failure instead of stopping at the first (so one run reports them all).

Checks excluded, and why:

- ``object_level_authorization``: whether one user can reach another's objects; every
  key here sees the whole service (scopes, not owners), so there is nothing to check.
  (``ignored_auth`` runs: the app is fuzzed with keys required, every case carrying an
  admin key but those that leave the ``Authorization`` header out on purpose.)
- ``use_after_free``, ``ensure_resource_availability``: stateful checks over links
  between operations; the document declares none and cases are generated one
  operation at a time.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from pydantic import SecretStr
from schemathesis.checks import CHECKS, load_all_checks
from schemathesis.generation.modes import GenerationMode

from segxferd.store.keys import generate_token
from segxferd.store.params import KNOWN_PARAMS
from tests.segxferd._apihelpers import mug_off, run_jobs

__all__ = ["EXCLUDED", "FuzzReport", "fuzz", "keyed", "seed"]

EXCLUDED = frozenset(
    {"object_level_authorization", "use_after_free", "ensure_resource_availability"}
)


#: The title of ``positive_data_acceptance``'s failure.
REJECTED = "Schema-valid request rejected"
#: Refusals of valid-per-schema requests that no schema can rule out, by problem slug:
#: an opaque cursor this API did not issue, file contents (a mesh, a zip, an import
#: file), and a grasp that does not fit its mesh (barycentric coordinates summing to
#: 1, a contact on the surface, within the gripper's opening). Counted in the report,
#: as are refusals of a category parameter inside a section (``_in_section``).
SCHEMA_CANNOT_SAY = frozenset(
    {
        "invalid-cursor",
        "invalid-mesh",
        "invalid-archive",
        "invalid-import",
        "empty-upload",
        "unsafe-archive",
        "unsupported-file-type",
        "invalid-grasp",
    }
)


def seed(client: TestClient) -> None:
    """A processed category of two small mugs, sampled grasps propagated, a task label."""
    cat = client.post("/v1/categories", json={"name": "mugs", "params": {"seed": 0}})
    assert cat.status_code == 201, cat.text
    files = [("files", (n, d, "application/octet-stream")) for n, d in mug_off(2, 600)]
    up = client.post(f"/v1/categories/{cat.json()['id']}/meshes", files=files)
    assert up.status_code == 202, up.text
    assert run_jobs(client) == 2  # segment, align
    mesh_id = up.json()["meshes"][0]["id"]
    body = {"n": 4, "seed": 0, "propagate": True}
    sample = client.post(f"/v1/meshes/{mesh_id}/grasps/sample", json=body)
    assert sample.status_code == 202, sample.text
    run_jobs(client)
    grasps = client.get(f"/v1/meshes/{mesh_id}/grasps").json()["items"]
    assert grasps, "sampling stored no grasp"
    label = client.post(f"/v1/grasps/{grasps[0]['id']}/labels", json={"name": "pour"})
    assert label.status_code == 201, label.text


@dataclass
class FuzzReport:
    """What a run sent and found: cases per operation, failures by (check, operation)."""

    cases: int = 0
    operations: int = 0
    statuses: Counter = field(default_factory=Counter)
    failures: dict[tuple[str, str], str] = field(default_factory=dict)
    no_negative: list[str] = field(default_factory=list)
    excused: Counter = field(default_factory=Counter)

    def summary(self) -> str:
        lines = [
            f"{self.cases} cases over {self.operations} operations; statuses "
            f"{dict(sorted(self.statuses.items()))}; refusals no schema can state "
            f"{dict(self.excused)}; no negative case for {self.no_negative}"
        ]
        lines += [f"{check} {op}: {msg}" for (check, op), msg in sorted(self.failures.items())]
        return "\n".join(lines)


def _failures(exc: BaseException) -> list[Any]:
    inner = getattr(exc, "exceptions", None)
    if inner:
        out = []
        for e in inner:
            out += _failures(e)
        return out
    return [exc]


def _rejection_slug(response: Any) -> str | None:
    """The problem slug of a refusal, or None for a body that is not a problem."""
    try:
        body = response.json()
    except ValueError:
        return None
    kind = body.get("type", "") if isinstance(body, dict) else ""
    return kind.rsplit("/", 1)[-1] or None


def keyed(settings: Any) -> tuple[Any, str]:
    """``settings`` requiring API keys, with a bootstrap admin key; and that key."""
    token = generate_token()
    return settings.model_copy(update={"auth": "keys", "bootstrap_key": SecretStr(token)}), token


#: The sections of a category's ``params`` (the rest of its keys are scalars the
#: schema states in full).
_SECTIONS = frozenset(KNOWN_PARAMS) - {"seed", "physical_size", "scale", "units"}


def _in_section(response: Any) -> bool:
    """A refused category parameter inside a section (``params.clustering.tol``): the
    document states the top level of ``params`` (keys, types, bounds, exclusions) but
    not each section's library parameters (:func:`segxferd.store.params.params_json_schema`)."""
    try:
        field_name = response.json().get("field", "")
    except (ValueError, AttributeError):
        return False
    parts = field_name.split(".") if isinstance(field_name, str) else []
    return len(parts) >= 2 and parts[0] == "params" and parts[1] in _SECTIONS


def _run(
    operation: Any,
    mode: str,
    max_examples: int,
    excluded: list,
    report: FuzzReport,
    token: str | None,
) -> None:
    @given(case=operation.as_strategy(generation_mode=GenerationMode(mode)))
    @settings(
        max_examples=max_examples,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    def run(case: Any) -> None:
        report.cases += 1
        if token is not None and "Authorization" in (case.headers or {}):
            case.headers["Authorization"] = f"Bearer {token}"  # a generated one is no key
        response = case.call()
        report.statuses[response.status_code] += 1
        try:
            case.validate_response(response, excluded_checks=excluded)
        except (Exception, BaseExceptionGroup) as exc:  # recorded, the run goes on
            failures = _failures(exc)
            titles = {str(getattr(f, "title", type(f).__name__)) for f in failures}
            slug = _rejection_slug(response)
            if titles == {REJECTED} and slug in SCHEMA_CANNOT_SAY:
                report.excused[slug] += 1
                return
            if titles == {REJECTED} and slug == "invalid-params" and _in_section(response):
                report.excused["invalid-params (in a section)"] += 1
                return
            for title in titles:
                key = (title, f"{mode} {operation.label}")
                # the group's text: every failure, the response and a curl line
                report.failures.setdefault(key, str(exc)[:1500])

    try:
        run()
    except Unsatisfiable:  # nothing to negate (an operation with no input)
        if mode == "positive":
            raise
        report.no_negative.append(operation.label)


def fuzz(
    app: Any,
    max_examples: int,
    modes: tuple[str, ...] = ("positive", "negative"),
    token: str | None = None,
) -> FuzzReport:
    """Run schemathesis over every operation of ``app``'s document; ``token`` is the
    key sent by every case that carries an ``Authorization`` header (:func:`keyed`)."""
    load_all_checks()
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    excluded = [c for c in CHECKS.get_all() if getattr(c, "__name__", "") in EXCLUDED]
    report = FuzzReport()
    for result in schema.get_all_operations():
        operation = result.ok()
        report.operations += 1
        for mode in modes:
            _run(operation, mode, max_examples, excluded, report, token)
    return report

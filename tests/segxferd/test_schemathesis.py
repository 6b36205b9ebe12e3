"""schemathesis over the whole OpenAPI document, in process (ASGI), on a small seeded
SQLite database: every operation, positive and negative examples, every check that
applies (``tests/segxferd/_fuzz.py`` says which do not, and why). No server error, no
response outside the document, no valid request refused, no invalid one accepted.

The longer run, also on Postgres, is ``benchmarks/fuzz_api.py``.
"""

from __future__ import annotations

import re
from pathlib import Path

from fastapi.testclient import TestClient

from segxferd.api.app import create_app
from tests.segxferd._apihelpers import make_settings
from tests.segxferd._fuzz import fuzz, seed

#: Examples per operation and generation mode: about a minute for the whole document.
MAX_EXAMPLES = 10

#: Findings that belong to the "bounds" part of issue 14 (ids constrained to the
#: column's range; every category parameter stated in the schema). Each is matched
#: narrowly and reported by the test's output; once that part lands, none occurs and
#: this list is to be emptied.
KNOWN_OPEN = {
    # a path id beyond SQLite's signed 64-bit INTEGER: 500 (OverflowError)
    "Server error": re.compile(r"/-?\d{19,}(/|\s|$|\?)"),
    # params is a free-form object in the schema; unknown keys are refused
    "Schema-valid request rejected": re.compile(r"invalid-params.*unknown key"),
}


def _open_findings(failures: dict[tuple[str, str], str]) -> dict[tuple[str, str], str]:
    out = {}
    for (title, op), text in failures.items():
        pattern = KNOWN_OPEN.get(title)
        if pattern is None or not pattern.search(text):
            out[title, op] = text
    return out


def test_the_whole_api_under_schemathesis(tmp_path: Path) -> None:
    settings = make_settings(tmp_path, max_faces=20_000)
    settings.database_url = f"sqlite:///{tmp_path / 'fuzz.db'}"
    app = create_app(settings)
    with TestClient(app, raise_server_exceptions=False) as client:
        seed(client)
        report = fuzz(app, MAX_EXAMPLES)
    print(report.summary())  # shown with -s, and on failure
    assert not _open_findings(report.failures), report.summary()
    assert report.operations >= 30 and report.cases >= report.operations * 2
    assert report.statuses[200] > 0 and sum(report.statuses.values()) == report.cases

"""schemathesis over the whole OpenAPI document, in process (ASGI), on a small seeded
SQLite database: every operation, positive and negative examples, every check that
applies (``tests/segxferd/_fuzz.py`` says which do not, and why). No server error, no
response outside the document, no valid request refused, no invalid one accepted.

The longer run, also on Postgres, is ``benchmarks/fuzz_api.py``.
"""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from segxferd.api.app import create_app
from tests.segxferd._apihelpers import make_settings
from tests.segxferd._fuzz import fuzz, keyed, seed

#: Examples per operation and generation mode: about a minute for the whole document.
MAX_EXAMPLES = 10


def test_the_whole_api_under_schemathesis(tmp_path: Path) -> None:
    settings = make_settings(tmp_path, max_faces=20_000)
    settings.database_url = f"sqlite:///{tmp_path / 'fuzz.db'}"
    settings, token = keyed(settings)  # keys required: ignored_auth has something to check
    app = create_app(settings)
    auth = {"Authorization": f"Bearer {token}"}
    with TestClient(app, raise_server_exceptions=False, headers=auth) as client:
        seed(client)
        report = fuzz(app, MAX_EXAMPLES, token=token)
    print(report.summary())  # shown with -s, and on failure
    assert not report.failures, report.summary()
    assert report.operations >= 30 and report.cases >= report.operations * 2
    assert report.statuses[200] > 0 and sum(report.statuses.values()) == report.cases

"""Uploads under their bounds (issue 14, rows 1, 4, 5 and 7): zip members streamed and
refused at the per-file cap, the unzipped total and the compression ratio (a zip bomb
barely moves the server's memory, measured in a fresh process); corrupt deflate and
every parser failure a 422 naming the file; identical files parsed once and a file
already stored not parsed again; parsing with no database connection held; the
parse pool's limits; RFC 6266 downloads of any file name."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import textwrap
import time
import urllib.parse
import zipfile
from pathlib import Path

import numpy as np
import psutil
import pytest
from fastapi.testclient import TestClient

from segxferd.api.app import create_app
from segxferd.api.parse_pool import ParsePool
from segxferd.errors import InvalidMeshError
from tests.segxferd._apihelpers import make_settings, mug_off, record_parses

pytest_plugins = ["tests.segxferd._db", "tests.segxferd._api"]

REPO = Path(__file__).resolve().parents[2]


def _category(api: TestClient) -> int:
    return api.post("/v1/categories", json={"name": "mugs"}).json()["id"]


def _upload(api: TestClient, cat: int, items: list[tuple[str, bytes]], **data):
    files = [("files", (n, d, "application/octet-stream")) for n, d in items]
    return api.post(f"/v1/categories/{cat}/meshes", files=files, data=data)


def _zip(members: list[tuple[str, bytes]], method: int = zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as z:
        for name, data in members:
            z.writestr(name, data)
    return buf.getvalue()


def _mesh_count(api: TestClient, cat: int) -> int:
    return len(api.get(f"/v1/categories/{cat}/meshes").json()["items"])


def test_a_member_past_the_compression_ratio_is_413(api: TestClient) -> None:
    cat = _category(api)
    bomb = _zip([("a.off", b" " * (8 * 1024 * 1024))])
    resp = _upload(api, cat, [("bomb.zip", bomb)])
    assert resp.status_code == 413, resp.text
    assert "SEGXFER_MAX_ZIP_RATIO" in resp.json()["detail"]
    assert resp.json()["file"] == "bomb.zip/a.off"
    assert _mesh_count(api, cat) == 0


def test_the_unzipped_total_is_capped(engine, tmp_path) -> None:
    mugs = mug_off(3)
    settings = make_settings(tmp_path, max_unzipped_bytes=2 * len(mugs[0][1]) + 10)
    with TestClient(create_app(settings, engine=engine), raise_server_exceptions=False) as api:
        cat = _category(api)
        resp = _upload(api, cat, [("m.zip", _zip(mugs))])
        assert resp.status_code == 413, resp.text
        assert "SEGXFER_MAX_UNZIPPED_BYTES" in resp.json()["detail"]
        assert _mesh_count(api, cat) == 0


def test_corrupt_deflate_is_422_naming_the_member(api: TestClient) -> None:
    cat = _category(api)
    name, data = mug_off(1)[0]
    good = _zip([(name, data)])
    header_end = 30 + len(name)  # the local header (no extra field), then the deflate data
    corrupt = bytearray(good)
    for i in range(header_end + 10, header_end + 60):
        corrupt[i] ^= 0x5A
    resp = _upload(api, cat, [("bad.zip", bytes(corrupt))])
    assert resp.status_code == 422, resp.text
    body = resp.json()
    assert body["type"].endswith("/invalid-archive")
    assert body["file"] == f"bad.zip/{name}"
    assert _mesh_count(api, cat) == 0


def test_a_zip_with_too_many_entries_is_refused_before_its_directory(engine, tmp_path) -> None:
    settings = make_settings(tmp_path, max_files=2)
    with TestClient(create_app(settings, engine=engine), raise_server_exceptions=False) as api:
        cat = _category(api)
        many = _zip([(f"d{i}/", b"") for i in range(9)], zipfile.ZIP_STORED)
        resp = _upload(api, cat, [("many.zip", many)])
        assert resp.status_code == 413, resp.text
        assert "9 entries" in resp.json()["detail"]


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        (b"OFF\n4 4 0\n0 0 0\n1e300 0 0\n0 1e300 0\n0 0 1e300\n" + b"3 0 1 2\n" * 4, "beyond"),
        (b"OFF\n4 4 0\n0 0 0\n1e200 0 0\n0 1 0\n0 0 1\n" + b"3 0 1 2\n" * 4, "beyond"),
        (b"OFF\n9223372036854775808 4 0\n0 0 0\n", "64-bit"),
        (b"OFF\n4 4 0\n0 0 0\nnan 0 0\n0 1 0\n0 0 1\n" + b"3 0 1 2\n" * 4, "non-finite"),
        (b"OFF\n4 4 0\n0 0 0\n1 0", "declares"),
    ],
)
def test_parser_failures_are_422_naming_the_file(api: TestClient, body: bytes, reason: str) -> None:
    cat = _category(api)
    resp = _upload(api, cat, [("probe.off", body)])
    assert resp.status_code == 422, resp.text
    assert resp.json()["file"] == "probe.off"
    assert reason in resp.json()["detail"]


def test_identical_files_are_parsed_once_and_stored_ones_not_again(api: TestClient) -> None:
    calls = record_parses(api)
    cat = _category(api)
    (a, data_a), (b, data_b) = mug_off(2)
    resp = _upload(api, cat, [(a, data_a), ("copy.off", data_a), (b, data_b), ("c2.off", data_a)])
    assert resp.status_code == 202, resp.text
    assert calls == [[a, b]]
    assert [m["created"] for m in resp.json()["meshes"]] == [True, False, True, False]
    assert len({m["id"] for m in resp.json()["meshes"]}) == 2
    again = _upload(api, cat, [("again.off", data_b), ("z.zip", _zip([("x.off", data_a)]))])
    assert again.status_code == 200, again.text
    assert calls[-1] == []
    assert _mesh_count(api, cat) == 2


def test_a_parse_over_the_memory_limit_is_422() -> None:
    """Past the address-space limit the parse fails with a MemoryError, or its
    process dies (twice): either way a 422 naming the file and the setting. The mesh is
    large enough (30k faces: arrays of ~700 kB, each its own mapping) that the parse
    cannot run in heap the forked process already holds."""
    name, data = mug_off(1, target_faces=30_000)[0]
    pool = ParsePool(1, 60, memory_bytes=1)
    try:
        with pytest.raises(InvalidMeshError, match="SEGXFER_PARSE_MEMORY_BYTES") as info:
            pool.parse([(name, data, "off")])
        assert info.value.extensions["file"] == name
    finally:
        pool.close()


def test_a_pool_found_shut_down_is_started_again() -> None:
    """A pool another request's parse left broken or shut down is replaced, and the
    files are parsed in the new one."""
    name, data = mug_off(1)[0]
    pool = ParsePool(1, 60, memory_bytes=4 * 1024**3)
    try:
        pool._pool().shutdown()  # as a concurrent restart leaves it
        parsed = pool.parse([(name, data, "off")])
        assert len(parsed[0].faces) > 0
    finally:
        pool.close()


def test_an_idle_pool_stops_its_processes_and_starts_them_again() -> None:
    """After ``idle_seconds`` without a parse the processes are gone (their memory
    given back); the next parse starts them again and parses as before. A parse in
    flight is never stopped: the timer only runs once the last one finished."""
    name, data = mug_off(1)[0]
    pool = ParsePool(1, 60, memory_bytes=4 * 1024**3, idle_seconds=0.2)
    try:
        first = pool.parse([(name, data, "off")])
        pids = set(pool._executor._processes)
        assert pool.running and pids
        deadline = time.monotonic() + 30
        while pool.running and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not pool.running
        for pid in pids:  # the process exits (it was stopped, not only forgotten)
            while psutil.pid_exists(pid) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == "zombie"
        again = pool.parse([(name, data, "off")])
        assert pool.running and set(pool._executor._processes).isdisjoint(pids)
        np.testing.assert_array_equal(again[0].faces, first[0].faces)
    finally:
        pool.close()
    assert not pool.running
    never = ParsePool(1, 60, memory_bytes=4 * 1024**3, idle_seconds=None)
    try:
        never.parse([(name, data, "off")])
        time.sleep(0.5)
        assert never.running
    finally:
        never.close()


def _grid_off(n: int) -> bytes:
    """An n x n vertex grid surface as OFF (2 (n-1)^2 triangles)."""
    u, v = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    verts = np.column_stack([u.ravel(), v.ravel(), np.zeros(n * n)])
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    tris = np.concatenate(
        [np.column_stack([a, a + 1, a + n]), np.column_stack([a + 1, a + n + 1, a + n])]
    )
    out = io.BytesIO()
    out.write(f"OFF\n{len(verts)} {len(tris)} 0\n".encode())
    np.savetxt(out, verts, fmt="%g")
    np.savetxt(out, np.column_stack([np.full(len(tris), 3), tris]), fmt="%d")
    return out.getvalue()


def test_a_parse_over_the_cpu_limit_is_killed_and_the_pool_recovers() -> None:
    big = _grid_off(700)  # ~1M triangles: several CPU seconds to parse
    name, small = mug_off(1)[0]
    pool = ParsePool(1, seconds=0.5, memory_bytes=4 * 1024**3)
    try:
        with pytest.raises(InvalidMeshError, match="SEGXFER_PARSE_SECONDS") as info:
            pool.parse([("big.off", big, "off")])
        assert info.value.extensions["file"] == "big.off"
        parsed = pool.parse([(name, small, "off")])  # a fresh pool after the kill
        assert len(parsed[0].faces) > 0
    finally:
        pool.close()


def test_a_zip_bomb_does_not_grow_the_server(tmp_path) -> None:
    """In a fresh process (so the peak RSS is this request's): the server's VmHWM
    (peak resident set, /proc/self/status) grows less than 200 MB while a zip of 32
    members of 64 MiB of spaces each (2 GiB unzipped) is refused."""
    script = textwrap.dedent(
        f"""
        import io, json, zipfile, zlib
        from fastapi.testclient import TestClient
        from segxferd.api.app import create_app
        from segxferd.settings import Settings

        def hwm_kb():
            for line in open("/proc/self/status"):
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])

        def bomb():
            buf = io.BytesIO()
            chunk = b" " * (1024 * 1024)
            with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
                for i in range(32):
                    with z.open(f"m{{i}}.off", "w", force_zip64=False) as fh:
                        for _ in range(64):
                            fh.write(chunk)
            return buf.getvalue()

        data = bomb()
        settings = Settings(data_dir={str(tmp_path)!r},
                            database_url="sqlite:///{tmp_path / "bomb.db"}")
        with TestClient(create_app(settings), raise_server_exceptions=False) as api:
            cat = api.post("/v1/categories", json={{"name": "b"}}).json()["id"]
            before = hwm_kb()
            resp = api.post(f"/v1/categories/{{cat}}/meshes",
                            files=[("files", ("bomb.zip", data, "application/zip"))])
            after = hwm_kb()
            n = len(api.get(f"/v1/categories/{{cat}}/meshes").json()["items"])
        print(json.dumps({{"status": resp.status_code, "zip": len(data),
                          "grew_kb": after - before, "meshes": n}}))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
        check=True,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["status"] == 413, result
    assert result["meshes"] == 0
    assert result["zip"] < 4 * 1024 * 1024
    assert result["grew_kb"] < 200 * 1024, result


@pytest.mark.parametrize(
    ("name", "fallback"),
    [
        ("杯子.off", "__.off"),
        ('evil.exe"; dummy=".off', "evil.exe__ dummy=_.off"),
        ("naïve 100%.off", "na_ve 100_.off"),
        ("plain-name.off", "plain-name.off"),
    ],
)
def test_any_upload_name_downloads_with_an_rfc_6266_header(
    api: TestClient, name: str, fallback: str
) -> None:
    cat = _category(api)
    data = mug_off(1)[0][1]
    boundary = "b0undary"  # the name's bytes as they are (httpx would percent-encode '"')
    quoted = name.replace('"', '\\"')
    body = (
        (
            f"--{boundary}\r\n"
            f'Content-Disposition: form-data; name="files"; filename="{quoted}"\r\n'
            "Content-Type: application/octet-stream\r\n\r\n"
        ).encode()
        + data
        + f"\r\n--{boundary}--\r\n".encode()
    )
    resp = api.post(
        f"/v1/categories/{cat}/meshes",
        content=body,
        headers={"content-type": f"multipart/form-data; boundary={boundary}"},
    )
    assert resp.status_code == 202, resp.text
    mesh = resp.json()["meshes"][0]
    assert mesh["name"] == name
    down = api.get(f"/v1/meshes/{mesh['id']}/file")
    assert down.status_code == 200
    assert down.content == data
    header = down.headers["content-disposition"]
    assert header.isascii()
    assert f'filename="{fallback}"' in header
    parts = [p.strip() for p in header.split(";")]
    assert parts[0] == "attachment" and len(parts) == 3  # nothing injected
    encoded = parts[2].removeprefix("filename*=UTF-8''")
    assert urllib.parse.unquote(encoded, errors="strict") == name


def test_an_export_of_a_unicode_category_keeps_its_name(api: TestClient) -> None:
    cat = api.post("/v1/categories", json={"name": "杯子"}).json()["id"]
    resp = api.get(f"/v1/categories/{cat}/export", params={"format": "jsonl"})
    assert resp.status_code == 200, resp.text
    header = resp.headers["content-disposition"]
    assert header.isascii()
    assert 'filename="category.jsonl"' in header
    assert header.endswith("filename*=UTF-8''" + urllib.parse.quote("杯子.jsonl"))

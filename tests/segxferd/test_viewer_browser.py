"""The viewer in a real browser: Debian's Chromium (``/usr/bin/chromium``, or
``$SEGXFER_CHROMIUM``) driven by Playwright without a browser download.

Against a real service with the demo category processed (``tests/segxferd/_viewer.py``)
the viewer is started in this process and a headless Chromium opens it: the GUI shows
the category, the WebGL canvas is not blank (pixel statistics of a screenshot), a
mouse click on a gripper in the 3D view shows that grasp's record with its
provenance (its source grasp, from the API), and the *Jump to source* button
highlights the source. Skipped, with the reason, when Chromium or Playwright is
missing (``.ci/run`` installs Chromium where apt is available).

The click is a real one on the canvas: the test turns the camera to the grasp
(:meth:`Viewer.focus`, looking at its center through the finger at its second
contact), then clicks the middle of the canvas, where that finger is; viser's
raycast in the page reports the click, as it would for a person's.
"""

from __future__ import annotations

import io
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

pytest_plugins = ["tests.segxferd._viewer"]

CHROMIUM = os.environ.get("SEGXFER_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
#: Headless Chromium on a machine with no GPU and no network: software WebGL
#: (SwiftShader through ANGLE), nothing that phones home.
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]

if not Path(CHROMIUM).is_file():
    pytest.skip(
        f"no Chromium at {CHROMIUM} (apt-get install chromium; .ci/run does)",
        allow_module_level=True,
    )
sync_api = pytest.importorskip(
    "playwright.sync_api", reason="playwright is not installed (pip install -e '.[dev]')"
)
Image = pytest.importorskip("PIL.Image", reason="Pillow is not installed")
viewer_module = pytest.importorskip("segxferd.viewer", reason="viser is not installed")


def _wait(what: str, fn, timeout: float = 60.0, poll: float = 0.2):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(poll)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def viewer(demo_viewer):
    return demo_viewer


@pytest.fixture(scope="module")
def page(viewer):
    # Playwright starts Chromium on a fresh profile of its own (a temporary
    # --user-data-dir) each launch.
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(viewer.url, wait_until="domcontentloaded", timeout=60_000)
            page.wait_for_selector("canvas", timeout=60_000)
            yield page
        finally:
            browser.close()


def _canvas_pixels(page) -> np.ndarray:
    png = page.locator("canvas").first.screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def test_the_demo_category_loads_and_is_drawn(viewer, page):
    name = viewer.data.category.name
    n = len(viewer.data.grasps)
    page.get_by_text(f"{n} of {n} grasps shown").wait_for(timeout=60_000)
    assert name in page.inner_text("body")
    _wait("a client connected", lambda: viewer.server.get_clients())

    def drawn():
        pixels = _canvas_pixels(page)
        colours = np.unique(pixels.reshape(-1, 3) // 8, axis=0)  # 32 levels per channel
        background = np.all(pixels > 240, axis=2)  # viser's white background
        return (pixels, colours) if len(colours) > 50 and background.mean() < 0.97 else None

    pixels, colours = _wait("the meshes drawn on the canvas", drawn, timeout=90, poll=1.0)
    assert pixels.std() > 10
    # the clusters' colours are on the canvas: the bodies' blue and the handles' orange
    assert len(colours) > 50


def test_clicking_a_gripper_shows_its_provenance(viewer, page):
    _wait("a client connected", lambda: viewer.server.get_clients())
    transferred = [g for g in viewer.data.grasps.values() if g.kind == "transferred"]
    assert transferred, "the demo has transferred grasps"
    grasp = transferred[0]
    source = viewer.api.grasp(grasp.id).provenance.up[0].grasp.id
    assert source == grasp.parent_id
    viewer.focus(grasp.id)
    time.sleep(2.0)  # the camera's move, rendered in software
    box = page.locator("canvas").first.bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.get_by_text(f"Grasp {grasp.id}", exact=True).wait_for(timeout=30_000)
    body = page.inner_text("body")
    assert f"source grasp {source} on mesh {viewer.data.grasps[source].mesh_id}" in body
    assert "segment pair" in body and "LCP" in body and "repaired:" in body

    page.get_by_role("button", name="Jump to source").click()
    _wait("the source highlighted", lambda: viewer._source == source, timeout=30)
    assert tuple(viewer._handles[source].color) == viewer_module.SOURCE


@pytest.mark.parametrize(
    ("path", "rendered"), [("/docs", ".opblock"), ("/redoc", "[data-section-id]")]
)
def test_the_api_docs_render_with_no_network(viewer, page, path, rendered):
    # Swagger UI and ReDoc come from the service itself (fastapi-offline): with every
    # request to another host refused, the pages still render every operation. The
    # one outside request is ReDoc's footer logo (an image on its CDN, compiled into
    # its bundle): offline only that picture is missing.
    base = str(viewer.api.base_url).rstrip("/")
    outside: list[str] = []

    def only_the_service(route):
        if route.request.url.startswith(base):
            route.continue_()
        else:
            outside.append((route.request.resource_type, route.request.url))
            route.abort()

    context = page.context.browser.new_context()
    docs = context.new_page()
    try:
        docs.route("**/*", only_the_service)
        # the service's Content-Security-Policy (segxferd/api/security_headers.py)
        # must not block anything the page needs (it blocks ReDoc's outside logo too)
        refused: list[str] = []
        docs.on(
            "console",
            lambda m: refused.append(m.text) if "Content Security Policy" in m.text else None,
        )
        docs.goto(base + path, wait_until="domcontentloaded", timeout=60_000)
        docs.wait_for_selector(rendered, timeout=60_000)
        n = docs.locator(rendered).count()
        assert n >= 20, f"{path}: {n} operations rendered"
        assert [url for kind, url in outside if kind != "image"] == [], outside
        assert [m for m in refused if not m.startswith("Loading the image 'https://")] == []
    finally:
        context.close()

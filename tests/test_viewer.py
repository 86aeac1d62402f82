"""The 3-D viewer at /viewer: off by default, its files and API, and the page in headless Chromium.

The browser is Debian's ``chromium`` (``./dev`` installs it when it can), driven from the
command line (``--dump-dom`` for the page's markers, ``--screenshot`` for a picture) with
virtual time, against a real server on 127.0.0.1. Every browser call has a hard timeout,
and the flags keep it off the network: no background services, and every host name but
127.0.0.1 resolves to nothing.
"""

from __future__ import annotations

import asyncio
import html.parser
import importlib.util
import io
import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
import urllib.parse
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import start_server, stop_server

from orbitgrasp.model.grasp import PANDA
from orbitgrasp.service.routes.viewer import STATIC_DIR

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--disable-dev-shm-usage", "--no-proxy-server", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
    "--window-size=1280,800", "--hide-scrollbars", "--virtual-time-budget=60000",
]
BROWSER_TIMEOUT_S = 120
PANEL_WIDTH = 330  # the side panel (viewer.css); the canvas is to its right
BACKGROUND = np.array([0x1D, 0x20, 0x26]) / 255.0


@pytest.fixture(scope="module")
def viewer_url() -> Iterator[str]:
    proc, url = start_server("--viewer")
    try:
        yield url
    finally:
        stop_server(proc)


def chromium(url: str, *args: str) -> str:
    """Run headless Chromium on ``url`` with a fresh profile; its stdout (hard timeout)."""
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip("chromium is not installed (apt-get install chromium; ./dev does it as root)")
    assert url.startswith("http://127.0.0.1:")
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile:
        proc = subprocess.Popen(
            [CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *args, url],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        )
        try:
            out, err = proc.communicate(timeout=BROWSER_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            pytest.fail(f"chromium did not finish within {BROWSER_TIMEOUT_S} s on {url}")
    assert proc.returncode == 0, err[-2000:]
    return out


class _Body(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.attrs: dict[str, str | None] = {}
        self.canvases = 0
        self.links: list[str] = []
        self.selected: list[str] = []
        self.ticks: list[str] = []
        self._in_ticks = 0

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        found = dict(attrs)
        if tag == "body":
            self.attrs = found
        self.canvases += tag == "canvas"
        if tag == "a" and found.get("href"):
            self.links.append(found["href"])
        if tag == "option" and "selected" in found:
            self.selected.append(found.get("value") or "")
        if found.get("id") == "legend-ticks":
            self._in_ticks = 1
        elif self._in_ticks and tag == "span":
            self._in_ticks = 2

    def handle_endtag(self, tag: str) -> None:
        if self._in_ticks == 2 and tag == "span":
            self._in_ticks = 1
        elif self._in_ticks and tag == "div":
            self._in_ticks = 0

    def handle_data(self, data: str) -> None:
        if self._in_ticks == 2 and data.strip():
            self.ticks.append(data.strip())


def page_state(url: str) -> _Body:
    body = _Body()
    body.feed(chromium(url, "--dump-dom"))
    return body


def test_the_viewer_is_off_by_default(server_url: str) -> None:
    for path in ("/viewer/", "/viewer/viewer.js", "/viewer/api/config", "/viewer/api/scene"):
        assert httpx.get(server_url + path, timeout=10).status_code == 404, path


def test_viewer_files_and_api(viewer_url: str) -> None:
    r = httpx.get(f"{viewer_url}/viewer", timeout=10)
    assert r.status_code in (301, 302, 307, 308) and r.headers["location"].endswith("/viewer/")
    page = httpx.get(f"{viewer_url}/viewer/", timeout=10)
    assert page.status_code == 200 and "importmap" in page.text and "<canvas" in page.text
    for path in ("viewer.js", "vendor/three.module.min.js", "vendor/three.core.min.js", "vendor/OrbitControls.js"):
        r = httpx.get(f"{viewer_url}/viewer/{path}", timeout=10)
        assert r.status_code == 200 and "javascript" in r.headers["content-type"], path
    config = httpx.get(f"{viewer_url}/viewer/api/config", timeout=10).json()
    assert config["gripper"]["finger_depth"] == PANDA.finger_depth
    assert config["gripper"]["tcp_to_hand_origin"] == PANDA.tcp_to_hand_origin
    bad = httpx.get(f"{viewer_url}/viewer/api/scene", params={"scene": "shelf"}, timeout=10)
    assert bad.status_code == 422 and "scene" in bad.json()["detail"]
    schema = httpx.get(f"{viewer_url}/openapi.json", timeout=10).json()
    assert not [p for p in schema["paths"] if p.startswith("/viewer")]


def test_viewer_files_load_nothing_from_elsewhere() -> None:
    own = {name: (STATIC_DIR / name).read_text() for name in ("index.html", "viewer.js", "viewer.css")}
    for name, text in own.items():
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}/", text, re.IGNORECASE), name
    imports = re.search(r'<script type="importmap">(.*?)</script>', own["index.html"], re.DOTALL).group(1)
    assert all(v.startswith("./") for v in re.findall(r'"[^"]+":\s*"([^"]+)"', imports))
    vendor = STATIC_DIR / "vendor"
    for name, allowed in (("three.module.min.js", {"./three.core.min.js"}), ("OrbitControls.js", {"three"}),
                          ("three.core.min.js", set())):
        code = re.sub(r"/\*.*?\*/", "", (vendor / name).read_text(), flags=re.DOTALL)  # not the doc comments
        found = set(re.findall(r"""(?:\bfrom\s*|\bimport\s*\(\s*)["']([^"']+)["']""", code))
        assert found <= allowed, (name, found)
    assert "0.187.0" in (vendor / "README.md").read_text() and (vendor / "LICENSE").is_file()
    size = sum(p.stat().st_size for p in vendor.iterdir())
    assert size < 900_000, f"vendored three.js grew to {size} bytes"


def test_viewer_renders_a_synthetic_cloud_in_headless_chromium(viewer_url: str, tmp_path: Path) -> None:
    # The synthetic cloud goes through the page's .npy reader, like an upload.
    body = page_state(f"{viewer_url}/viewer/?demo=synthetic&format=npy&min_quality=0&top_k=10")
    state = body.attrs
    assert state.get("data-state") == "rendered", state
    assert body.canvases == 1
    assert int(state["data-points"]) > 1000 and int(state["data-grasps"]) == 10
    assert int(state["data-nonblank"]) > 5000
    assert body.ticks == ["0.00", "0.25", "0.50", "0.75", "1.00"]  # the quality colour bar is labelled
    assert json.loads(state["data-funnel"])["returned"] == 10

    shot = tmp_path / "viewer.png"
    chromium(f"{viewer_url}/viewer/?demo=synthetic&format=ply&min_quality=0&top_k=10", f"--screenshot={shot}")
    print(f"viewer screenshot: {shot}")
    from matplotlib.image import imread

    image = imread(io.BytesIO(shot.read_bytes()), format="png")[..., :3]
    assert image.shape[:2] == (800, 1280)
    canvas = image[:, PANEL_WIDTH + 10:]
    drawn = np.abs(canvas - BACKGROUND).sum(-1) > 0.05
    assert drawn.mean() > 0.01, "the canvas is blank"
    assert len(np.unique((canvas[drawn] * 255).round().astype(np.uint8), axis=0)) > 20  # points, grasps, heat map


@pytest.mark.skipif(importlib.util.find_spec("pybullet") is None, reason="needs pybullet (the sim extra)")
def test_viewer_shows_a_simulated_scene(viewer_url: str, tmp_path: Path) -> None:
    scene = httpx.get(f"{viewer_url}/viewer/api/scene", params={"scene": "pile", "seed": 1}, timeout=60).json()
    assert scene["points"]["shape"][0] > 1000 and len(scene["camera_position"]) == 3
    body = page_state(f"{viewer_url}/viewer/?demo=scene&scene=pile&seed=1")
    assert body.attrs.get("data-state") == "rendered", body.attrs
    assert int(body.attrs["data-points"]) > 500 and int(body.attrs["data-nonblank"]) > 5000
    # The drop-down and the inputs show the scene on display and what it was detected with.
    assert body.selected == ["pile"] and body.attrs["data-scene"] == "pile 1"
    query = dict(urllib.parse.parse_qsl(body.attrs["data-query"]))
    assert np.allclose([float(v) for v in query["camera_position"].split(",")], scene["camera_position"], atol=1e-4)
    assert float(query["table_height"]) == pytest.approx(scene["table_height"])
    assert body.attrs["data-table"] == f"given {scene['table_height']}"


def test_the_empty_page_links_the_demos_and_uploads_take_camera_table_and_workspace(viewer_url: str) -> None:
    empty = page_state(f"{viewer_url}/viewer/")
    assert empty.attrs.get("data-state") == "ready"
    assert "?demo=scene&scene=pile&seed=0" in empty.links and "?demo=synthetic" in empty.links
    page = httpx.get(f"{viewer_url}/viewer/", timeout=10).text
    for field in ('id="camera"', 'id="table-height"', 'id="workspace"'):
        assert field in page, field
    # The upload path (the page's .npy reader) with the three inputs filled from the URL.
    url = (f"{viewer_url}/viewer/?demo=synthetic&format=npy&min_quality=0&top_k=5"
           "&camera=0.5,-0.2,0.5&table_height=0.05&workspace=0,0,0.04,0.3,0.3,0.3")
    body = page_state(url)
    assert body.attrs.get("data-state") == "rendered", body.attrs
    query = dict(urllib.parse.parse_qsl(body.attrs["data-query"]))
    assert query["camera_position"] == "0.5,-0.2,0.5" and query["table_height"] == "0.05"
    assert query["workspace"] == "0,0,0.04,0.3,0.3,0.3"
    assert body.attrs["data-table"] == "given 0.05"
    bad = page_state(f"{viewer_url}/viewer/?demo=synthetic&format=npy&camera=1,2")
    assert bad.attrs.get("data-state") == "error" and "camera" in bad.attrs["data-error"]


def test_with_a_token_the_page_loads_and_the_viewer_api_needs_the_token() -> None:
    from orbitgrasp.service.main import create_app
    from orbitgrasp.service.settings import Settings

    app = create_app(Settings(viewer=True, token="s3cret", warm_up=False))  # no lifespan: no model needed

    async def calls() -> list[httpx.Response]:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://127.0.0.1") as c:
            return [await c.get("/viewer/"), await c.get("/viewer/api/config"),
                    await c.get("/viewer/api/config", headers={"Authorization": "Bearer s3cret"})]

    page, refused, ok = asyncio.run(calls())
    assert page.status_code == 200 and refused.status_code == 401
    assert ok.status_code == 200 and ok.json()["scene_kinds"] == ["pile", "packed"]

"""Every Python snippet of README.md's client section and of client/README.md runs, in
order, against a live local server.

The snippets of one document share a namespace (as in a notebook: the async example uses
the quick start's ``points``). They run in a folder holding the files they name
(``cloud.npy``, ``scan.pcd``: a synthetic tabletop scene seen from ``(0.38, 0.54, 0.41)``
with the table at z = 0.05), with ``$ORBITGRASP_URL`` and every ``http://127.0.0.1:8000``
pointing at the test's server.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from orbitgrasp.model.synthetic import synthetic_depth_scene

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_URL = "http://127.0.0.1:8000"
FENCE = re.compile(r"^```python\n(.*?)^```", re.M | re.S)


def section(text: str, title: str) -> str:
    """The text of the ``## title`` section, up to the next ``## `` heading."""
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end != -1 else len(text)]


def python_blocks(text: str) -> list[str]:
    return FENCE.findall(text)


DOCUMENTS = {
    "README.md#the-client": lambda: section((ROOT / "README.md").read_text(), "The client"),
    "client/README.md": lambda: (ROOT / "client" / "README.md").read_text(),
}


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    scene = synthetic_depth_scene(seed=1)
    assert np.allclose(scene.camera_position, (0.38, 0.54, 0.41), atol=0.01)
    assert scene.table_height == 0.05
    points = scene.points[np.random.default_rng(0).permutation(len(scene.points))[:20000]]
    folder = tmp_path_factory.mktemp("snippets")
    np.save(folder / "cloud.npy", points.astype(np.float32))
    header = (
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {len(points)}\nHEIGHT 1\nPOINTS {len(points)}\nDATA ascii\n"
    )
    (folder / "scan.pcd").write_text(header + "\n".join(" ".join(f"{v:.5f}" for v in p) for p in points) + "\n")
    return folder


def test_the_documents_have_snippets():
    for name, read in DOCUMENTS.items():
        assert python_blocks(read()), name


@pytest.mark.parametrize("name", list(DOCUMENTS))
def test_the_snippets_run_against_a_live_server(name, server_url, workdir, monkeypatch, capsys):
    monkeypatch.chdir(workdir)
    monkeypatch.setenv("ORBITGRASP_URL", server_url)
    monkeypatch.delenv("ORBITGRASP_TOKEN", raising=False)
    namespace: dict = {"__name__": "__snippet__"}
    for i, block in enumerate(python_blocks(DOCUMENTS[name]())):
        code = compile(block.replace(DEFAULT_URL, server_url), f"{name}[{i}]", "exec")
        try:
            exec(code, namespace)
        except SystemExit as stop:  # a snippet that stops says why
            pytest.fail(f"{name} snippet {i} stopped: {stop}\n{block}")
    out = namespace["out"]
    assert out.grasps, out.why_empty()
    assert out.funnel is not None and out.funnel.returned == len(out.grasps)
    capsys.readouterr()

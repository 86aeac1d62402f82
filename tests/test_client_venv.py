"""The client installed into a fresh virtual environment: installs, imports and runs its
CLI with nothing but httpx, numpy and pydantic (no torch, pybullet or open3d).

pip reaches the package index for the build backend and the three dependencies; when it
cannot reach any index the test is skipped with pip's reason, any other failure fails.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "pybullet", "open3d", "scipy", "orbitgrasp")
#: pip's words when no index could be reached (no network, DNS, proxy).
OFFLINE = re.compile(
    r"NewConnectionError|Failed to establish a new connection|Temporary failure in name resolution|"
    r"Name or service not known|Network is unreachable|ProxyError|Max retries exceeded|"
    r"ConnectTimeoutError|Read timed out|No connection could be made"
)

PROBE = """
import importlib.metadata, importlib.util, json, sys
import numpy as np
import orbitgrasp_client
from orbitgrasp_client import AsyncOrbitGraspClient, OrbitGraspClient, RetryPolicy, cli, io, robot
from orbitgrasp_client._wire import detect_body
body = detect_body(np.zeros((2000, 3), np.float32), None, {"num_centers": 2}, "auto")
print(json.dumps({
    "version": orbitgrasp_client.__version__,
    "dist_version": importlib.metadata.version("orbitgrasp-client"),
    "requires": sorted(importlib.metadata.requires("orbitgrasp-client")),
    "loaded": sorted(m for m in sys.modules if m.split(".")[0] in HEAVY),
    "findable": sorted(m for m in HEAVY if importlib.util.find_spec(m) is not None),
    "pose": robot.urscript_pose(np.eye(4), digits=1),
    "body": [body.content_type, len(body.content)],
    "prefix": sys.prefix,
}))
"""


@pytest.mark.slow
def test_the_client_installs_and_runs_in_a_fresh_venv_without_heavy_packages(tmp_path):
    source = tmp_path / "client"  # a copy: the build writes build/ and egg-info/ next to the sources
    shutil.copytree(ROOT / "client", source, ignore=shutil.ignore_patterns("*.egg-info", "build", "__pycache__"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    install = subprocess.run(
        [str(py), "-m", "pip", "install", "--disable-pip-version-check", "-q", str(source)],
        capture_output=True, text=True, timeout=900,
    )
    if install.returncode != 0:
        output = install.stdout + install.stderr
        if OFFLINE.search(output):
            pytest.skip(f"pip cannot reach a package index: {OFFLINE.search(output).group(0)}")
        pytest.fail(f"pip install failed:\n{output[-4000:]}")

    probe = subprocess.run([str(py), "-c", f"HEAVY = {HEAVY!r}\n{PROBE}"], capture_output=True, text=True,
                           timeout=120, cwd=tmp_path)
    assert probe.returncode == 0, probe.stderr
    info = json.loads(probe.stdout)
    assert Path(info["prefix"]) == venv  # its own environment, not ours
    assert info["loaded"] == [] and info["findable"] == []
    assert info["version"] == info["dist_version"]
    assert sorted(re.split(r"[<>=!~ ]", r)[0] for r in info["requires"]) == ["httpx", "numpy", "pydantic"]
    assert info["pose"] == "p[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]"
    assert info["body"] == ["application/octet-stream", 2000 * 12]

    cli = venv / "bin" / "orbitgrasp-client"
    help_ = subprocess.run([str(cli), "--help"], capture_output=True, text=True, timeout=60)
    assert help_.returncode == 0 and "detect" in help_.stdout and "health" in help_.stdout
    down = subprocess.run([str(cli), "--url", "http://127.0.0.1:9", "--retries", "0", "health"],
                          capture_output=True, text=True, timeout=60)
    assert down.returncode == 1 and down.stderr.count("\n") == 1 and "cannot reach" in down.stderr

"""The layout contract: namespaced packages, one console script, a torch-free client."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]
MAPPED = {"orbitgrasp": "orbitgrasp", "orbitgrasp.model": "model", "orbitgrasp.service": "service",
          "orbitgrasp.simulator": "simulator"}


def test_every_package_folder_is_listed_in_pyproject():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert config["package-dir"] == MAPPED
    found = set()
    for name, folder in MAPPED.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            found.add(".".join([name, *rel.parts]) if rel.parts else name)
    assert sorted(found) == sorted(config["packages"])


def test_no_top_level_generic_packages_are_installed():
    dist = importlib.metadata.distribution("orbitgrasp")
    top = {name.split(".")[0] for name in (dist.read_text("top_level.txt") or "orbitgrasp").split()}
    assert top <= {"orbitgrasp"}
    for generic in ("model", "service", "client", "simulator"):
        spec = subprocess.run(
            [sys.executable, "-c", f"import importlib.util,sys; sys.exit(importlib.util.find_spec('{generic}') is not None)"],
            cwd="/", capture_output=True,
        )
        assert spec.returncode == 0, f"a top-level package '{generic}' is importable"


def test_console_script_and_help():
    eps = {ep.name: ep.value for ep in importlib.metadata.entry_points(group="console_scripts")}
    assert eps["orbitgrasp"] == "orbitgrasp.cli:main"
    assert eps["orbitgrasp-client"] == "orbitgrasp_client.cli:main"
    out = subprocess.run([sys.executable, "-m", "orbitgrasp", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "serve" in out.stdout


def test_client_imports_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['pybullet'] = None\n"
        "import orbitgrasp_client\n"
        "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    deps = importlib.metadata.requires("orbitgrasp-client")
    assert sorted(d.split(">")[0].split("=")[0] for d in deps) == ["httpx", "numpy", "pydantic"]


def test_package_data_covers_the_viewer():
    """Non-editable installs (wheels, Docker images) carry every file the viewer serves."""
    import fnmatch

    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    for package, folder, sub in (("orbitgrasp.service", "service", "viewer"),):
        files = [p.relative_to(ROOT / folder).as_posix() for p in (ROOT / folder / sub).rglob("*") if p.is_file()]
        files = [f for f in files if "__pycache__" not in f and not f.endswith(".py")]
        assert files, f"nothing under {folder}/{sub}"
        missing = [f for f in files if not any(fnmatch.fnmatch(f, g) for g in data[package])]
        assert not missing, f"not in [tool.setuptools.package-data] {package}: {missing}"

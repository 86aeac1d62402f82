"""docker/compose.yaml and .dockerignore, parsed (no Docker engine runs here), and the
service behaviour the compose file relies on: an empty ORBITGRASP_TOKEN is no token."""

from __future__ import annotations

import re
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml
from conftest import start_server, stop_server

from orbitgrasp.model.synthetic import synthetic_depth_scene
from orbitgrasp.service.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker" / "compose.yaml"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _env(service: dict) -> dict[str, str]:
    env = service["environment"]
    return dict(env) if isinstance(env, dict) else dict(e.split("=", 1) for e in env)


def _host_ports(service: dict) -> set[str]:
    return {p.rsplit(":", 1)[0] for p in service["ports"]}


def test_every_service_is_cpu_limited_with_as_many_torch_threads(compose):
    for name, service in compose["services"].items():
        assert "cpus" in service, name
        threads = _env(service)["ORBITGRASP_TORCH_THREADS"]
        assert re.fullmatch(r"\$\{ORBITGRASP_TORCH_THREADS:-\d+\}", threads), threads
        assert re.fullmatch(r"\$\{ORBITGRASP_CPUS:-\d+(\.\d+)?\}", str(service["cpus"]))


def test_custom_weights_come_through_a_read_only_volume(compose):
    text = COMPOSE.read_text()
    commented = re.search(r"#\s*ORBITGRASP_MODEL_PATH:\s*(\S+)", text)
    assert commented, "compose.yaml shows how to set ORBITGRASP_MODEL_PATH"
    for name, service in compose["services"].items():
        assert service["read_only"] is True
        mounts = [v.rsplit(":", 2) for v in service["volumes"]]
        targets = {target: mode for _, target, mode in mounts}
        assert targets.get("/weights") == "ro", name
        assert commented.group(1).startswith("/weights/")
        # an unset model path would be the bundled model; an empty one would not load
        assert "ORBITGRASP_MODEL_PATH" not in _env(service)
    assert (ROOT / "docker" / "weights").is_dir()


def test_cpu_and_cuda_services_do_not_claim_the_same_host_port(compose):
    cpu, cuda = compose["services"]["orbitgrasp"], compose["services"]["orbitgrasp-cuda"]
    assert _host_ports(cpu).isdisjoint(_host_ports(cuda))
    assert "127.0.0.1:8000" in _host_ports(cpu)
    assert cuda["profiles"] == ["cuda"] and "profiles" not in cpu
    for service in (cpu, cuda):
        assert all(p.startswith("127.0.0.1:") for p in service["ports"])


def test_the_token_is_passed_through_and_may_be_empty(compose):
    for service in compose["services"].values():
        assert _env(service)["ORBITGRASP_TOKEN"] == "${ORBITGRASP_TOKEN:-}"


@pytest.mark.parametrize("value", ["", " ", "\t\n"])
def test_an_empty_or_blank_token_is_no_token(value, monkeypatch):
    monkeypatch.setenv("ORBITGRASP_TOKEN", value)
    assert Settings().token is None
    assert Settings(token=value).token is None
    assert Settings(token="s3cret").token.get_secret_value() == "s3cret"


def test_dockerignore_keeps_the_context_small_and_the_image_inputs_in():
    lines = {
        line.strip().rstrip("/").lstrip("/")
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    }
    for heavy in (".venv", ".git", "datasets", "runs", "**/__pycache__", ".pytest_cache", ".hypothesis"):
        assert heavy in lines, heavy
    copied = set()
    for dockerfile in (ROOT / "docker").glob("Dockerfile.*"):
        for match in re.finditer(r"^COPY (?!--from)(.+) \S+$", dockerfile.read_text(), re.M):
            copied.update(match.group(1).split())
    assert {"pyproject.toml", "README.md", "model", "service"} <= copied
    assert copied.isdisjoint(lines), copied & lines


def test_a_server_with_an_empty_token_answers_without_a_header():
    proc, url = start_server(env={"ORBITGRASP_TOKEN": "", "ORBITGRASP_WARM_UP": "false"})
    try:
        assert httpx.get(f"{url}/v1/model", timeout=30).status_code == 200
        scene = synthetic_depth_scene(seed=1)
        points = scene.points[np.random.default_rng(0).permutation(len(scene.points))[:2000]]
        body = {"points": points.tolist(), "camera_position": scene.camera_position.tolist(), "num_centers": 1}
        assert httpx.post(f"{url}/v1/grasps", json=body, timeout=120).status_code == 200
    finally:
        stop_server(proc)

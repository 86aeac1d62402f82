"""Shared fixtures: a real uvicorn server on 127.0.0.1 and the benchmark object folder."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_OBJECTS = ROOT.parent / "shared" / "objects"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(*args: str, env: dict[str, str] | None = None, timeout: float = 60.0):
    """``orbitgrasp serve`` in a subprocess on a free loopback port; waits for /readyz.

    The server's output goes to a temporary file (a pipe nobody reads would block a
    server that logs every request); :func:`server_log` reads it.
    """
    port = free_port()
    log = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(
        [sys.executable, "-m", "orbitgrasp", "serve", "--host", "127.0.0.1", "--port", str(port), *args],
        env={**os.environ, **(env or {})},
        stdout=log,
        stderr=subprocess.STDOUT,
        text=True,
    )
    proc.log_file = log
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited early:\n{server_log(proc)}")
        try:
            if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError(f"server not ready within {timeout} s:\n{server_log(proc)}")


def server_log(proc: subprocess.Popen) -> str:
    """Everything a server from :func:`start_server` has written so far."""
    log = proc.log_file
    log.flush()
    log.seek(0)
    return log.read()


def stop_server(proc: subprocess.Popen) -> None:
    """Terminate a server from :func:`start_server` (SIGTERM, then SIGKILL after 30 s)."""
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.fixture(scope="session")
def server_url() -> Iterator[str]:
    proc, url = start_server()
    try:
        yield url
    finally:
        stop_server(proc)


@pytest.fixture(scope="session")
def shared_objects() -> Path:
    if not SHARED_OBJECTS.is_dir():
        pytest.skip("../shared/objects is absent")
    return SHARED_OBJECTS

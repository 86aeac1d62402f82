"""The service started by ``orbitgrasp serve`` on 127.0.0.1, through the client SDK."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from orbitgrasp.service.main import create_app
from orbitgrasp_client import APIConnectionError, APIStatusError, OrbitGraspClient

ROOT = Path(__file__).resolve().parents[1]


def test_health_ready_and_model_card(server_url):
    with OrbitGraspClient(base_url=server_url) as client:
        assert client.health() == {"status": "ok"}
        assert client.ready() == {"status": "ready"}
        card = client.model_info()
    assert card["name"] and "trained" in card


def test_unknown_route_is_a_404_status_error(server_url):
    with OrbitGraspClient(base_url=server_url) as client:
        try:
            client._get("/no-such-route")
        except APIStatusError as e:
            assert e.status_code == 404
        else:
            raise AssertionError("expected a 404")


def test_unreachable_service_is_a_connection_error():
    with OrbitGraspClient(base_url="http://127.0.0.1:9", timeout=2) as client:
        try:
            client.health()
        except APIConnectionError:
            pass
        else:
            raise AssertionError("expected a connection error")


def test_openapi_json_matches_the_app():
    committed = json.loads((ROOT / "openapi.json").read_text())
    assert committed == create_app().openapi(), (
        "openapi.json is stale: regenerate with "
        "`.venv/bin/python -m orbitgrasp.service.openapi > openapi.json`"
    )


def test_grpc_stubs_match_the_proto():
    pytest.importorskip("grpc_tools")
    from orbitgrasp.service.grpc_codegen import STUBS, generate

    for name, text in generate().items():
        assert (STUBS / name).read_text() == text, (
            f"service/_proto/{name} is stale: regenerate with `.venv/bin/python -m orbitgrasp.service.grpc_codegen`"
        )

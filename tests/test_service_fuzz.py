"""Fuzz the API from the committed openapi.json (schemathesis) against the real server.

Every generated request, valid or not, must get a documented status below 500 whose body
matches the documented schema. Bounded: a fixed number of examples per operation and
media type, no shrinking, so it stays well under a minute on 2 cores.
"""

from __future__ import annotations

from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, Phase, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

ROOT = Path(__file__).resolve().parents[1]

# .npy bodies: arbitrary bytes and bytes that start like a .npy file.
schemathesis.openapi.media_type(
    "application/x-npy", st.one_of(st.binary(max_size=256), st.binary(max_size=128).map(lambda b: b"\x93NUMPY\x01\x00" + b))
)

schema = schemathesis.openapi.from_path(ROOT / "openapi.json")

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


@schema.parametrize()
@settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    database=None,
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=list(HealthCheck),
)
def test_api_answers_every_request_with_a_documented_non_5xx(case, server_url):
    response = case.call(base_url=server_url, timeout=30)
    assert response.status_code < 500, (case.as_curl_command(), response.text[:500])
    case.validate_response(response, checks=CHECKS)

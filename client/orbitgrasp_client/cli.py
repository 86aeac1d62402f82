"""``orbitgrasp-client``: talk to a running service from the shell."""

from __future__ import annotations

import argparse
import json
import sys

from ._client import OrbitGraspClient
from ._errors import APIError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="orbitgrasp-client", description=__doc__)
    parser.add_argument("--url", default=None, help="service URL (default $ORBITGRASP_URL)")
    parser.add_argument("--token", default=None, help="bearer token (default $ORBITGRASP_TOKEN)")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("health", help="liveness, readiness and the served model")
    args = parser.parse_args(argv)
    try:
        with OrbitGraspClient(base_url=args.url, token=args.token) as client:
            if args.command == "health":
                print(json.dumps({"health": client.health(), "model": client.model_info()}, indent=2))
    except APIError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

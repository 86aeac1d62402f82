"""Prints the service's OpenAPI document: ``python -m orbitgrasp.service.openapi > openapi.json``."""

import json

from .main import create_app

if __name__ == "__main__":
    print(json.dumps(create_app().openapi(), indent=2, sort_keys=True))

"""Every default of the client, in one place."""

DEFAULT_BASE_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT_S = 30.0
ENV_BASE_URL = "ORBITGRASP_URL"
ENV_TOKEN = "ORBITGRASP_TOKEN"

"""Structured logs: one JSON object per line, with the request id of the request being served.

The request id lives in a context variable set by the request middleware (HTTP) or the
gRPC servicer, so every log record made while serving a request carries it, whichever
module logs. :func:`configure_logging` is called by ``orbitgrasp serve``, not on import.
"""

from __future__ import annotations

import contextvars
import json
import logging
import re
import sys
import time
import uuid
from typing import Any

__all__ = ["JsonFormatter", "configure_logging", "new_request_id", "request_id_var", "valid_request_id"]

#: The id of the request being served in this context ("-" outside a request).
request_id_var: contextvars.ContextVar[str] = contextvars.ContextVar("orbitgrasp_request_id", default="-")

_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")

#: LogRecord attributes that are not user fields.
_STANDARD = set(logging.LogRecord("", 0, "", 0, "", (), None).__dict__) | {"message", "asctime", "taskName", "color_message"}


def valid_request_id(value: str | None) -> str | None:
    """``value`` when it is a usable request id (1-128 of ``A-Za-z0-9._:-``), else ``None``."""
    return value if value is not None and _ID.match(value) else None


def new_request_id() -> str:
    return uuid.uuid4().hex


class JsonFormatter(logging.Formatter):
    """``{"ts", "level", "logger", "msg", "request_id", ...extra fields}`` on one line."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
            "request_id": getattr(record, "request_id", None) or request_id_var.get(),
        }
        for key, value in record.__dict__.items():
            if key not in _STANDARD and key not in out:
                out[key] = value
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


class _TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        record.request_id = getattr(record, "request_id", None) or request_id_var.get()
        return super().format(record)


def configure_logging(level: str = "info", fmt: str = "json") -> None:
    """Route every logger (ours and uvicorn's) to stderr in ``fmt`` at ``level``."""
    handler = logging.StreamHandler(sys.stderr)
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(_TextFormatter("%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers[:] = []
        lg.propagate = True

"""Service settings, from arguments or the environment (prefix ``ORBITGRASP_``)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings"]


class Settings(BaseSettings):
    """Everything the service reads at start-up.

    Each field can be set by ``ORBITGRASP_<NAME>`` (e.g. ``ORBITGRASP_PORT=9000``);
    ``orbitgrasp serve`` options override the environment.
    """

    model_config = SettingsConfigDict(env_prefix="ORBITGRASP_", extra="forbid")

    host: str = "127.0.0.1"
    port: int = 8000
    model_path: Path | None = None  # None: the bundled default model
    device: Literal["cpu", "cuda"] = "cpu"
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    warm_up: bool = True  # one detection on a synthetic scene before /readyz says ready

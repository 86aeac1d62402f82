"""Service settings, from arguments or the environment (prefix ``ORBITGRASP_``)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from orbitgrasp.model.cloud import Workspace
from orbitgrasp.model.cpu import usable_cores
from orbitgrasp.model.default import BUNDLED_MODELS

__all__ = ["Settings"]


def _workspace_box(text: str) -> Workspace:
    """``"x0,y0,z0,x1,y1,z1"`` (metres) as a :class:`Workspace`, which checks that the corners
    are finite and ordered; ``ValueError`` naming the setting otherwise."""
    try:
        numbers = [float(v) for v in text.split(",")]
    except ValueError:
        numbers = []
    if len(numbers) != 6:
        raise ValueError(f"workspace must be six numbers 'x0,y0,z0,x1,y1,z1' (metres), got {text!r}")
    return Workspace(lower=(numbers[0], numbers[1], numbers[2]), upper=(numbers[3], numbers[4], numbers[5]))


class Settings(BaseSettings):
    """Everything the service reads at start-up.

    Each field can be set by ``ORBITGRASP_<NAME>`` (e.g. ``ORBITGRASP_PORT=9000``,
    ``ORBITGRASP_CORS_ORIGINS='["https://lab.example"]'``); ``orbitgrasp serve`` options
    override the environment.
    """

    model_config = SettingsConfigDict(env_prefix="ORBITGRASP_", extra="forbid")

    # --- where and what
    host: str = Field("127.0.0.1", description="bind address; 127.0.0.1 unless in a container")
    port: int = Field(8000, ge=0, le=65535)
    grpc_port: int | None = Field(None, ge=0, le=65535, description="also serve gRPC on host:grpc_port")
    model: Literal[BUNDLED_MODELS] = Field(  # type: ignore[valid-type]
        "default",
        description="the bundled model to serve: default (Franka Panda labels), robotiq_2f85 (fine-tuned on "
        "Robotiq 2F-85 labels; its grasps are for that hand unless a request names another) or cpu_l3m2 (the "
        "lmax-3 CPU preset on Panda labels, about 1.7x the default's forward time); unused with model_path",
    )
    model_path: Path | None = Field(None, description="weights (.safetensors) to serve instead of a bundled model")
    device: Literal["cpu", "cuda"] = "cpu"
    precision: Literal["fp32", "bf16", "auto"] = Field(
        "fp32",
        description="the network's per-edge matmuls: fp32 (the same answers on every machine), bf16, or auto "
        "(bf16 only where the CPU has AMX or AVX512-BF16, or the GPU supports it); /v1/model says which runs",
    )
    forward_workers: int | None = Field(
        None, ge=1,
        description="CPU threads that share each forward pass, each taking a group of whole neighbourhoods "
        "(None: one per usable core on CPU; always 1 on CUDA)",
    )
    torch_threads: int | None = Field(
        None, ge=1, description="torch intra-op threads (None: 1 when forward_workers > 1, else torch's default)"
    )
    workspace: str | None = Field(
        None,
        description="the crop of every request that sends no workspace of its own, as 'x0,y0,z0,x1,y1,z1' "
        "(metres, the frame of the clouds): for a fixed camera, set once here so that controllers can send "
        "whole frames; a request's workspace replaces it; /v1/model says which is set",
    )
    warm_up: bool = Field(True, description="one detection on a synthetic scene before /readyz says ready")
    viewer: bool = Field(False, description="serve the interactive 3-D viewer at /viewer (keep off in production)")

    # --- logs
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    log_format: Literal["json", "text"] = Field("json", description="json: one object per line")

    # --- security
    token: SecretStr | None = Field(None, description="if set, every API route needs 'Authorization: Bearer <token>'")
    cors_origins: list[str] = Field(default_factory=list, description="allowed CORS origins; empty: CORS off")

    def compute_threads(self) -> tuple[int, int | None]:
        """``(forward workers, torch intra-op threads to set or None)`` for this device.

        On CPU the default preset's small operations do not share well across torch's
        intra-op threads, but whole groups of neighbourhoods do (:mod:`orbitgrasp.model.parallel`),
        so by default each core runs a group with one intra-op thread.
        """
        if self.device != "cpu":
            return 1, self.torch_threads
        workers = self.forward_workers or usable_cores()
        threads = self.torch_threads if self.torch_threads is not None else (1 if workers > 1 else None)
        return workers, threads

    @field_validator("workspace", mode="before")
    @classmethod
    def _parse_workspace(cls, value: object) -> object:
        """Six comma-separated numbers that make a :class:`Workspace`; blank means none."""
        if value is None or (isinstance(value, str) and not value.strip()):
            return None
        if not isinstance(value, str):
            raise ValueError("workspace must be 'x0,y0,z0,x1,y1,z1'")
        _workspace_box(value)
        return value.strip()

    def default_workspace(self) -> Workspace | None:
        """The :attr:`workspace` setting as a :class:`~orbitgrasp.model.cloud.Workspace` (``None``: unset)."""
        return None if self.workspace is None else _workspace_box(self.workspace)

    @field_validator("token", mode="before")
    @classmethod
    def _blank_token_is_none(cls, value: object) -> object:
        """An empty or whitespace token (``ORBITGRASP_TOKEN=""``, compose's ``${ORBITGRASP_TOKEN:-}``) is no token."""
        raw = value.get_secret_value() if isinstance(value, SecretStr) else value
        if isinstance(raw, str) and not raw.strip():
            return None
        return value

    # --- limits
    max_body_bytes: int = Field(32 * 1024 * 1024, ge=1024, description="larger request bodies get 413")
    max_points: int = Field(
        400_000, ge=1, description="clouds with more points get 422 (a whole 640 x 480 frame is 307,200)"
    )
    body_timeout_s: float = Field(30.0, gt=0, description="a body not received within this gets 408")
    header_timeout_s: float = Field(
        10.0, gt=0, description="a connection that has not sent a request's complete headers within this is closed"
    )
    max_inflight_body_bytes: int = Field(
        128 * 1024 * 1024, ge=1024,
        description="request bodies being received or parsed at once, in bytes; a body beyond this gets 503",
    )
    request_timeout_s: float = Field(
        60.0, gt=0, le=3600,
        description="longest a detection may take once admitted; later it gets 503 (a client may ask for less "
        "with the X-Request-Timeout header or a gRPC deadline)",
    )

    # --- predictor and batcher
    batch_max_size: int = Field(8, ge=1, description="at most this many requests per network forward")
    batch_max_neighbourhoods: int = Field(32, ge=1, description="and at most this many neighbourhoods (bounds memory)")
    batch_max_delay_ms: float = Field(
        10.0, ge=0, description="a batch waits at most this long for requests still being preprocessed"
    )
    queue_size: int = Field(32, ge=1, description="requests admitted at once (queued or running); more get 503")
    retry_after_s: int = Field(1, ge=1, description="Retry-After of a 503 when the queue is full")
    prepare_workers: int = Field(2, ge=1, description="threads for preprocessing and post-processing")

    # --- shutdown
    graceful_shutdown_s: float = Field(30.0, gt=0, description="time in-flight requests get to finish on SIGTERM")

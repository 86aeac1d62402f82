"""Python client for the OrbitGrasp grasp-detection service.

Depends only on httpx, numpy and pydantic: it installs and imports on a robot
controller without torch, pybullet or open3d.

- :class:`OrbitGraspClient`, :class:`AsyncOrbitGraspClient`: ``health``, ``ready``,
  ``model_info``, ``detect`` (raw float32 bodies for large clouds, retries, timeouts).
- :class:`DetectResponse`, :class:`Grasp`, :class:`Funnel`: typed answers with numpy
  accessors; ``DetectResponse.why_empty()`` says which stage left no grasp.
- :class:`NormalsWarning`: given normals that face away from the camera.
- :mod:`orbitgrasp_client.robot`: grasps in a robot base frame, pre-grasp and retreat
  waypoints, UR poses (``p[x, y, z, rx, ry, rz]``).
- :mod:`orbitgrasp_client.io`: PLY, PCD, NPZ and NPY readers; depth image to cloud.
- the errors of :mod:`orbitgrasp_client._errors`, all subclasses of :class:`APIError`.
"""

from . import io, robot
from ._client import AsyncOrbitGraspClient, NormalsWarning, OrbitGraspClient
from ._errors import (
    APIConnectionError,
    APIError,
    APIResponseValidationError,
    APIStatusError,
    APITimeoutError,
    AuthenticationError,
    BadRequestError,
    InternalServerError,
    NotFoundError,
    PayloadTooLargeError,
    ServiceUnavailableError,
    UnprocessableEntityError,
)
from ._retry import RetryPolicy
from ._types import DetectResponse, Float32Array, Funnel, Grasp
from ._wire import DetectOptions, WireFormat

__version__ = "0.2.0"
__all__ = [
    "APIConnectionError",
    "APIError",
    "APIResponseValidationError",
    "APIStatusError",
    "APITimeoutError",
    "AsyncOrbitGraspClient",
    "AuthenticationError",
    "BadRequestError",
    "DetectOptions",
    "DetectResponse",
    "Float32Array",
    "Funnel",
    "Grasp",
    "InternalServerError",
    "NormalsWarning",
    "NotFoundError",
    "OrbitGraspClient",
    "PayloadTooLargeError",
    "RetryPolicy",
    "ServiceUnavailableError",
    "UnprocessableEntityError",
    "WireFormat",
    "__version__",
    "io",
    "robot",
]

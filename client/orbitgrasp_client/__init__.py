"""Python client for the OrbitGrasp grasp-detection service.

Depends only on httpx, numpy and pydantic: it installs and imports on a robot
controller without torch, pybullet or open3d.
"""

from ._client import OrbitGraspClient
from ._errors import APIConnectionError, APIError, APIStatusError, APITimeoutError
from ._types import DetectResponse, Grasp

__version__ = "0.1.0"
__all__ = [
    "APIConnectionError",
    "APIError",
    "APIStatusError",
    "APITimeoutError",
    "DetectResponse",
    "Grasp",
    "OrbitGraspClient",
    "__version__",
]

"""The exception hierarchy of :mod:`orbitgrasp.model`.

Every error raised for bad input is a subclass of :class:`OrbitGraspError` and
``ValueError``, names the offending field and, where one applies, the limit.
The service maps these to 4xx responses.
"""

from __future__ import annotations

__all__ = [
    "EmptyCloudError",
    "InvalidInputError",
    "NonFiniteError",
    "NotEnoughPointsError",
    "OrbitGraspError",
    "ZeroNormalError",
]


class OrbitGraspError(ValueError):
    """Base class: bad input to an OrbitGrasp function.

    Attributes:
        field: name of the argument or request field at fault.
    """

    def __init__(self, message: str, *, field: str) -> None:
        super().__init__(message)
        self.field = field


class InvalidInputError(OrbitGraspError):
    """Wrong shape, dtype or value range."""


class NonFiniteError(OrbitGraspError):
    """NaN or infinite values; ``count`` says how many rows hold one."""

    def __init__(self, message: str, *, field: str, count: int) -> None:
        super().__init__(message, field=field)
        self.count = count


class EmptyCloudError(OrbitGraspError):
    """A point cloud with no points (possibly after cropping or filtering)."""


class ZeroNormalError(OrbitGraspError):
    """Normals of (near) zero length, which cannot be normalised."""

    def __init__(self, message: str, *, field: str, count: int) -> None:
        super().__init__(message, field=field)
        self.count = count


class NotEnoughPointsError(OrbitGraspError):
    """Fewer points than an operation needs (e.g. fewer points than k centres)."""

    def __init__(self, message: str, *, field: str, needed: int, got: int) -> None:
        super().__init__(message, field=field)
        self.needed = needed
        self.got = got

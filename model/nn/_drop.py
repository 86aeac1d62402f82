"""Equivariant dropout and drop path.

``EquivariantDropout``: ``(N, K, C)``; during training a Bernoulli mask per
``(node, channel)``, shared by all ``K`` coefficients (dropping single coefficients
would break equivariance), scaled by ``1 / (1 - p)``. ``DropPath``: drops a whole
residual branch per segment (neighbourhood) of a ragged batch, ``(N, K, C)`` with
``batch (N,)``. Both are the identity in eval mode.

Masks are drawn from torch's global generator, or, inside :func:`dropout_generator`, from
the generator it names for the calling thread: several threads that train one network
(each on its own neighbourhoods, :class:`~orbitgrasp.model.training.Trainer`'s
``data_parallel``) then each draw a reproducible stream, whatever the threads' timing.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DropPath", "EquivariantDropout", "dropout", "dropout_generator"]

_local = threading.local()


@contextmanager
def dropout_generator(generator: torch.Generator | None) -> Iterator[None]:
    """Draw this thread's dropout masks from ``generator`` inside the block (``None``: the global one)."""
    previous = getattr(_local, "generator", None)
    _local.generator = generator
    try:
        yield
    finally:
        _local.generator = previous


def _generator() -> torch.Generator | None:
    return getattr(_local, "generator", None)


def _keep_mask(shape: tuple[int, ...], p: float, like: Tensor) -> Tensor:
    """A Bernoulli(1 - p) mask of ``shape`` in ``like``'s dtype and device."""
    return torch.empty(shape, dtype=like.dtype, device=like.device).bernoulli_(1.0 - p, generator=_generator())


def dropout(x: Tensor, p: float, training: bool) -> Tensor:
    """``F.dropout``, with the mask from this thread's :func:`dropout_generator` where one is set."""
    if not training or p == 0.0:
        return x
    if _generator() is None:
        return F.dropout(x, p, training)  # the global stream, as before generators existed
    return x * _keep_mask(tuple(x.shape), p, x) / (1.0 - p)


class EquivariantDropout(nn.Module):
    """See the module doc."""

    def __init__(self, p: float) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout p must be in [0, 1), got {p}")
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = _keep_mask((*x.shape[:-2], 1, x.shape[-1]), self.p, x)
        return x * keep / (1.0 - self.p)

    def extra_repr(self) -> str:
        return f"p={self.p}"


class DropPath(nn.Module):
    """See the module doc."""

    def __init__(self, p: float) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"drop path p must be in [0, 1), got {p}")
        self.p = p

    def forward(self, x: Tensor, batch: Tensor, num_segments: int) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = _keep_mask((num_segments,), self.p, x)
        return x * (keep / (1.0 - self.p))[batch].view(-1, *([1] * (x.ndim - 1)))

    def extra_repr(self) -> str:
        return f"p={self.p}"

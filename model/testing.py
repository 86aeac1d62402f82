"""``assert_equivariant``: the numerical check every equivariant layer's test uses.

A function is checked on random rotations ``g`` (float64, Haar) and, for point inputs,
random translations ``t``: ``fn(g . x) == g . fn(x)`` within a tolerance per dtype, where
``g`` acts on each argument and output according to its :class:`Rep`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .so3 import random_rotations, sh_dim, wigner_D

__all__ = ["INVARIANT", "POINTS", "TOLERANCE", "VECTORS", "Rep", "assert_equivariant", "sh_rep"]

#: Default tolerance of the normalised error ``max|a - b| / max|b|`` per dtype.
TOLERANCE = {torch.float64: 1e-6, torch.float32: 1e-4, torch.bfloat16: 5e-2, torch.float16: 1e-2}


@dataclass(frozen=True)
class Rep:
    """How a tensor transforms under ``(g, t)``.

    kind: ``"points"`` (``x -> g x + t``, last axis 3), ``"vectors"`` (``x -> g x``,
    last axis 3), ``"invariant"`` (unchanged: scalars, indices, masks), or ``"sh"``
    (``x -> D(g) x`` along ``axis``, which has ``(lmax + 1) ** 2`` entries).
    """

    kind: str
    lmax: int = 0
    axis: int = -1

    def apply(self, x: Tensor, rotation: Tensor, translation: Tensor) -> Tensor:
        if self.kind == "invariant" or not torch.is_floating_point(x):
            return x
        r = rotation.to(x)
        if self.kind == "points":
            return x @ r.T + translation.to(x)
        if self.kind == "vectors":
            return x @ r.T
        if self.kind == "sh":
            if x.shape[self.axis] != sh_dim(self.lmax):
                raise ValueError(
                    f"sh axis {self.axis} has {x.shape[self.axis]} entries, "
                    f"expected {sh_dim(self.lmax)} for lmax={self.lmax}"
                )
            d = wigner_D(r, self.lmax)
            moved = x.movedim(self.axis, -1)
            return (moved @ d.T).movedim(-1, self.axis)
        raise ValueError(f"unknown representation kind {self.kind!r}")


POINTS = Rep("points")
VECTORS = Rep("vectors")
INVARIANT = Rep("invariant")


def sh_rep(lmax: int, axis: int = -1) -> Rep:
    """SH coefficients of degrees ``0..lmax`` along ``axis`` (e.g. ``axis=-2`` for ``(N, K, C)``)."""
    return Rep("sh", lmax=lmax, axis=axis)


def _as_tuple(x: Any) -> tuple[Any, ...]:
    return tuple(x) if isinstance(x, (tuple, list)) else (x,)


def assert_equivariant(
    fn: Callable[..., Tensor | Sequence[Tensor]],
    inputs: Sequence[tuple[Tensor, Rep]],
    outputs: Rep | Sequence[Rep],
    *,
    dtype: torch.dtype = torch.float64,
    trials: int = 3,
    translate: bool = True,
    tolerance: float | None = None,
    seed: int = 0,
) -> float:
    """Check ``fn(g . inputs) == g . fn(inputs)`` and return the largest normalised error.

    Floating inputs are cast to ``dtype``; ``fn`` must compute in that dtype (call
    ``module.double()`` first for float64). Each trial draws a rotation and, if
    ``translate``, a translation of scale 1 applied to ``POINTS`` inputs. The error of an
    output is ``max|fn(g.x) - g.fn(x)| / max|g.fn(x)|``.

    Raises:
        AssertionError: an error above ``tolerance`` (default :data:`TOLERANCE`).
    """
    out_reps = _as_tuple(outputs)
    tol = TOLERANCE[dtype] if tolerance is None else tolerance
    gen = torch.Generator().manual_seed(seed)
    args = [x.to(dtype) if torch.is_floating_point(x) else x for x, _ in inputs]
    reference = _as_tuple(fn(*args))
    if len(reference) != len(out_reps):
        raise ValueError(f"fn returned {len(reference)} outputs, {len(out_reps)} reps given")
    worst = 0.0
    for trial in range(trials):
        rotation = random_rotations(1, generator=gen)[0]
        translation = torch.randn(3, generator=gen, dtype=torch.float64) if translate else torch.zeros(3, dtype=torch.float64)
        moved = [rep.apply(x, rotation, translation) for x, (_, rep) in zip(args, inputs)]
        got = _as_tuple(fn(*moved))
        for i, (a, ref, rep) in enumerate(zip(got, reference, out_reps)):
            want = rep.apply(ref, rotation, translation)
            if not torch.is_floating_point(want):
                if not torch.equal(a, want):
                    raise AssertionError(f"output {i}: non-float output changed under rotation")
                continue
            scale = want.abs().max().clamp_min(1e-12)
            err = ((a.to(torch.float64) - want.to(torch.float64)).abs().max() / scale).item()
            worst = max(worst, err)
            if not err <= tol:
                raise AssertionError(
                    f"output {i} ({rep.kind}) not equivariant in trial {trial}: "
                    f"normalised error {err:.3g} > tolerance {tol:.3g} ({dtype})"
                )
    return worst

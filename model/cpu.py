"""What the CPU can do fast, and the precision that follows from it.

Machines of one kind differ: some x86 CPUs have AMX or AVX512-BF16 (bf16 matmuls several
times faster than float32), others AVX2 only, where torch emulates bf16 and it runs more
than 10x slower than float32. :func:`resolve_precision` turns ``"auto"`` into ``"bf16"``
only where the hardware has bf16 instructions (or, on CUDA, where the GPU supports bf16),
else ``"fp32"``. :func:`matmul_roofline` measures the matmul throughput of this machine,
now, so that a speed figure can be given as a fraction of it (never of a number measured
on another host).
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass
from functools import lru_cache

import torch

__all__ = [
    "BF16_FLAGS",
    "PRECISIONS",
    "CpuInfo",
    "cpu_info",
    "fast_bf16",
    "matmul_roofline",
    "resolve_precision",
    "usable_cores",
]

#: ``/proc/cpuinfo`` flags of hardware bf16 matmuls (Intel AMX; AVX-512 BF16, also on AMD Zen 4).
BF16_FLAGS = ("amx_bf16", "avx512_bf16")

#: Precision settings of the per-edge computation: ``auto`` resolves by capability.
PRECISIONS = ("auto", "fp32", "bf16")


@dataclass(frozen=True)
class CpuInfo:
    """The CPU model, its flags, and torch's vector capability (``AVX2``, ``AVX512``, ...)."""

    model: str
    flags: frozenset[str]
    torch_capability: str
    cores: int

    @property
    def bf16_flags(self) -> tuple[str, ...]:
        return tuple(f for f in BF16_FLAGS if f in self.flags)

    def describe(self) -> str:
        """One line: model, torch capability, bf16 hardware (for logs and speed figures)."""
        bf16 = "+".join(self.bf16_flags) or "no bf16 instructions"
        return f"{self.model} ({self.cores} cores, {self.torch_capability}, {bf16})"


def _read_cpuinfo(path: str = "/proc/cpuinfo") -> tuple[str, frozenset[str]]:
    model, flags = "", frozenset()
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and not model:
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = frozenset(value.split())
                if model and flags:
                    break
    except OSError:
        pass
    return model or platform.processor() or platform.machine(), flags


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask; the CPU count where there is none)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@lru_cache(maxsize=1)
def cpu_info() -> CpuInfo:
    """This machine's :class:`CpuInfo` (read once)."""
    model, flags = _read_cpuinfo()
    try:
        capability = torch.backends.cpu.get_cpu_capability()
    except AttributeError:  # pragma: no cover - older torch
        capability = "unknown"
    return CpuInfo(model=model, flags=flags, torch_capability=str(capability), cores=usable_cores())


def fast_bf16(device: torch.device | str = "cpu", *, flags: frozenset[str] | set[str] | None = None) -> bool:
    """Whether bf16 matmuls run in hardware on ``device``.

    CPU: one of :data:`BF16_FLAGS` among ``flags`` (default: this CPU's). CUDA:
    ``torch.cuda.is_bf16_supported()``.
    """
    dev = torch.device(device)
    if dev.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    have = cpu_info().flags if flags is None else flags
    return any(f in have for f in BF16_FLAGS)


def resolve_precision(
    precision: str, device: torch.device | str = "cpu", *, flags: frozenset[str] | set[str] | None = None
) -> str:
    """``"fp32"`` or ``"bf16"`` for a setting of :data:`PRECISIONS` on ``device``.

    ``auto``: bf16 where :func:`fast_bf16`, else float32. An explicit choice is kept.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "auto":
        return precision
    return "bf16" if fast_bf16(device, flags=flags) else "fp32"


def matmul_roofline(
    dtype: torch.dtype = torch.float32,
    *,
    n: int = 2048,
    repeat: int = 5,
    device: torch.device | str = "cpu",
    max_seconds: float = 20.0,
) -> float:
    """Best of ``repeat`` ``n x n`` matmuls on ``device``, in GFLOP/s (``2 n^3`` per product).

    Measured now, with torch's current thread count: the ceiling a speed figure of the
    same run is compared with. Stops early after ``max_seconds`` (emulated bf16 on an
    AVX2 CPU is slow); a result then comes from the products that finished.
    """
    dev = torch.device(device)
    a = torch.randn(n, n, device=dev).to(dtype)
    b = torch.randn(n, n, device=dev).to(dtype)
    out = torch.empty(n, n, device=dev, dtype=dtype)

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    torch.mm(a, b, out=out)  # warm-up
    sync()
    best, spent = float("inf"), 0.0
    for _ in range(repeat):
        t0 = time.perf_counter()
        torch.mm(a, b, out=out)
        sync()
        dt = time.perf_counter() - t0
        best, spent = min(best, dt), spent + dt
        if spent > max_seconds:
            break
    return 2.0 * n**3 / best / 1e9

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
    #: x86 ``cpu family`` and ``model`` numbers ("" where ``/proc/cpuinfo`` has none): one
    #: model name ("AMD EPYC") covers CPUs of very different speed, these tell them apart
    family: str = ""
    model_number: str = ""

    @property
    def bf16_flags(self) -> tuple[str, ...]:
        return tuple(f for f in BF16_FLAGS if f in self.flags)

    def describe(self) -> str:
        """One line: model (with family and model number), cores, torch capability, bf16
        hardware (for logs, model cards and speed figures)."""
        bf16 = "+".join(self.bf16_flags) or "no bf16 instructions"
        ident = f"family {self.family} model {self.model_number}, " if self.family and self.model_number else ""
        return f"{self.model} ({ident}{self.cores} cores, {self.torch_capability}, {bf16})"


def _read_cpuinfo(path: str = "/proc/cpuinfo") -> dict[str, str]:
    """The first processor's ``model name``, ``cpu family``, ``model`` and flags (x86
    ``flags`` or Arm ``Features``) from ``path``; missing keys are absent."""
    found: dict[str, str] = {}
    wanted = {"model name": "model", "cpu family": "family", "model": "model_number",
              "flags": "flags", "Features": "flags"}
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                if not line.strip():  # the end of the first processor's block
                    if found:
                        break
                    continue
                key, _, value = line.partition(":")
                name = wanted.get(key.strip())
                if name is not None and name not in found:
                    found[name] = value.strip()
    except OSError:
        pass
    return found


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask; the CPU count where there is none)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@lru_cache(maxsize=1)
def cpu_info() -> CpuInfo:
    """This machine's :class:`CpuInfo` (read once)."""
    info = _read_cpuinfo()
    try:
        capability = torch.backends.cpu.get_cpu_capability()
    except AttributeError:  # pragma: no cover - older torch
        capability = "unknown"
    return CpuInfo(
        model=info.get("model") or platform.processor() or platform.machine(),
        flags=frozenset(info.get("flags", "").split()),
        torch_capability=str(capability),
        cores=usable_cores(),
        family=info.get("family", ""),
        model_number=info.get("model_number", ""),
    )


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

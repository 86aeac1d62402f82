"""Pictures of the benchmark: a run folder's summary figure and one image per attempt.

- :func:`benchmark_figure`: from a run folder's ``summary.json`` and ``grasps.csv``
  (:func:`~.benchmark.run_benchmark`): GSR and DR per run with their mean +- std, and
  the attempts' outcomes (success and each failure reason) as bars.
- :func:`save_attempt_image`: the observed cloud of one attempt with the planner's
  grasps, the executed one highlighted and the outcome in the title
  (``BenchmarkConfig.save_images``). Drawing draws no random numbers, so the
  benchmark's results do not depend on it.

matplotlib is imported when a function runs (:mod:`orbitgrasp.model.render`).
"""

from __future__ import annotations

import csv
import json
from collections import Counter
from pathlib import Path

import numpy as np

from orbitgrasp.model.cloud import Workspace
from orbitgrasp.model.detection import Grasps
from orbitgrasp.model.render import agg_figure, png_bytes, render_grasps

from .planners import BENCHMARK_WORKSPACE

__all__ = ["attempt_image_path", "benchmark_figure", "save_attempt_image"]

#: At most this many of the planner's grasps are drawn per attempt image.
ATTEMPT_GRASPS = 20
_OUTCOME_COLORS = {"success": "#2ca02c", "no_grasp": "#7f7f7f"}


def _outcome_counts(run_dir: Path, summary: dict) -> dict[str, list[int]]:
    """Attempts per outcome and run, from ``grasps.csv`` (else the summary's totals)."""
    runs = len(summary["gsr"]["runs"])
    path = run_dir / "grasps.csv"
    if path.is_file() and path.stat().st_size:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        per_run = Counter((int(r["run"]), r["outcome"]) for r in rows)
        names = sorted({name for _, name in per_run})
        return {name: [per_run.get((run, name), 0) for run in range(runs)] for name in names}
    return {name: [count] for name, count in summary.get("failure_reasons", {}).items()}


def benchmark_figure(
    run_dir: str | Path, *, out: str | Path | None = None, size: tuple[int, int] = (1100, 440), dpi: int = 100
) -> bytes:
    """A PNG summarising a benchmark folder (``summary.json``, ``grasps.csv``).

    Left: GSR and DR (%) per run as bars, the mean as a line and mean +- std shaded.
    Right: attempts per outcome (success first, then the failure reasons), one segment
    per run.

    Raises:
        FileNotFoundError: ``run_dir/summary.json`` is missing.
    """
    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    counts = _outcome_counts(run_dir, summary)
    mpl, fig = agg_figure(size, dpi)
    left = fig.add_axes((0.06, 0.14, 0.4, 0.7))
    runs = len(summary["gsr"]["runs"])
    x = np.arange(runs)
    for k, (key, color) in enumerate((("gsr", "#1f77b4"), ("dr", "#ff7f0e"))):
        stat = summary[key]
        values = 100.0 * np.asarray(stat["runs"], dtype=np.float64)
        mean, std = 100.0 * stat["mean"], 100.0 * stat["std"]
        left.bar(x + (k - 0.5) * 0.38, values, width=0.36, color=color,
                 label=f"{key.upper()} {mean:.1f} ± {std:.1f} %")
        left.axhline(mean, color=color, linewidth=1.2, linestyle="--")
        left.axhspan(mean - std, mean + std, color=color, alpha=0.12, linewidth=0)
        for xi, v in zip(x + (k - 0.5) * 0.38, values):
            left.text(xi, v + 1.0, f"{v:.0f}", ha="center", fontsize=7)
    left.set_xticks(x, [f"run {i}" for i in x], fontsize=8)
    left.set_ylim(0.0, 125.0)
    left.set_yticks(np.arange(0, 101, 20))
    left.set_ylabel("%")
    left.set_title("grasp success rate and declutter rate per run", fontsize=10)
    left.legend(loc="upper center", ncol=2, fontsize=8, frameon=False)

    right = fig.add_axes((0.62, 0.14, 0.35, 0.7))
    names = sorted(counts, key=lambda n: (n != "success", n))
    bottom = np.zeros(len(names))
    shades = mpl.colormaps["tab10"]
    for run in range(max((len(v) for v in counts.values()), default=0)):
        values = np.array([counts[n][run] for n in names], dtype=np.float64)
        colors = [_OUTCOME_COLORS.get(n, shades(3 + i % 6)) for i, n in enumerate(names)]
        right.barh(names, values, left=bottom, color=colors, edgecolor="white", linewidth=1.0)
        bottom += values
    for i, total in enumerate(bottom):
        right.text(total, i, f" {int(total)}", va="center", fontsize=8)
    right.invert_yaxis()
    right.xaxis.set_major_locator(mpl.ticker.MaxNLocator(integer=True))
    right.set_xlabel("attempts")
    right.tick_params(labelsize=8)
    right.set_title("outcomes (success, failure reasons)", fontsize=10)
    right.set_xlim(0.0, max(1.0, float(bottom.max(initial=0.0))) * 1.15)

    config = summary.get("config", {})
    fig.suptitle(
        f"{summary.get('planner', '?')} — {config.get('scene', '?')}/{config.get('view', '?')}, "
        f"{summary.get('rounds', '?')} rounds, {summary.get('attempts', '?')} attempts, "
        f"{summary.get('seconds_per_attempt', 0.0):.2f} s/attempt",
        fontsize=11,
    )
    return png_bytes(fig, out)


def attempt_image_path(image_dir: str | Path, round_index: int, attempt: int) -> Path:
    """``image_dir/round{r:04d}_attempt{a:02d}.png``."""
    return Path(image_dir) / f"round{round_index:04d}_attempt{attempt:02d}.png"


def save_attempt_image(
    image_dir: str | Path,
    round_index: int,
    attempt: int,
    points: np.ndarray,
    grasps: Grasps | None,
    outcome: str,
    *,
    camera: np.ndarray | None = None,
    title: str = "",
    workspace: Workspace | None = BENCHMARK_WORKSPACE,
) -> Path:
    """Draw one attempt: the observed cloud (inside ``workspace``, the planners' crop),
    the planner's best grasps (at most :data:`ATTEMPT_GRASPS`), the executed one (the
    first) highlighted, seen from ``camera``; returns the path."""
    if workspace is not None and len(points):
        points = points[workspace.contains(points)]
    path = attempt_image_path(image_dir, round_index, attempt)
    path.parent.mkdir(parents=True, exist_ok=True)
    shown = grasps.take(np.arange(min(len(grasps), ATTEMPT_GRASPS))) if grasps is not None and len(grasps) else None
    executed = f", executed quality {shown.qualities[0]:.3f}" if shown is not None else ""
    render_grasps(
        points,
        shown,
        highlight=0 if shown is not None else None,
        camera=camera,
        title=f"{title}round {round_index}, attempt {attempt}: {outcome}{executed}",
        size=(800, 620),
        out=path,
    )
    return path

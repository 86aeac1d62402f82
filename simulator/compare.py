"""Paired comparison of benchmark folders: ``orbitgrasp benchmark compare DIR_A DIR_B ...``.

Every folder is one planner's benchmark (its ``config.json``, ``rounds.csv``,
``grasps.csv``). Per planner: GSR and DR as mean +- sample std over runs, a bootstrap 95 %
confidence interval over rounds (rounds resampled with replacement, GSR and DR pooled
over the resample), and the attempts per outcome (closed on nothing, pregrasp collision,
slipped, ...; ``no_grasp``: rounds ended with nothing offered), and the success rate of
the executed grasps per bin of predicted quality (:func:`calibration`). For each pair of folders
with the same scenes (the same scene settings; the planner, and the perception settings
``view``, ``noise_std``, ``camera`` and ``protocol``, may differ), the per-round paired
difference: the rounds both ran, resampled together, so that the scene-to-scene spread
cancels; a CI that excludes zero is a difference the rounds support. Where a perception
setting differs, the report names it (``differs`` in ``--json``): the difference is then
what that setting is worth on the same scenes (``--view multi`` against single).
"""

from __future__ import annotations

import argparse
import json
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, replace
from itertools import pairwise
from pathlib import Path

import numpy as np

from .benchmark import _NOT_ATTEMPTS, AttemptRecord, RoundRecord, _read_rows

__all__ = ["Folder", "bootstrap_ci", "card_entry", "compare_main", "load", "paired_difference", "report",
           "write_card"]

#: Benchmark settings that must agree for two folders' rounds to be the same scenes (the
#: scene stream of a round depends on nothing else: ``orbitgrasp.simulator.benchmark.round_rng``).
_SCENE_KEYS = ("scene", "seed", "split", "objects", "objects_per_round", "render_revision")
#: The perception settings: where these agree too, the rounds also share their first views
#: (the gripper and the planner may differ: they are what is compared). Where only these
#: differ the rounds are still paired by scene, and the difference is what the perception
#: setting is worth (multi-view against single view, one protocol against the other).
_PERCEPTION_KEYS = ("view", "noise_std", "camera", "protocol")


@dataclass
class Folder:
    """One benchmark folder, read back."""

    path: Path
    label: str
    benchmark: dict
    rounds: list[RoundRecord]
    attempts: list[AttemptRecord]

    def per_round(self) -> dict[tuple[int, int], np.ndarray]:
        """``(run, round) -> [successes, attempts, removed, placed]``."""
        return {(r.run, r.round): np.array([r.successes, r.attempts, r.removed, r.placed], float) for r in self.rounds}

    def runs(self) -> dict[int, np.ndarray]:
        out: dict[int, np.ndarray] = {}
        for (run, _), v in self.per_round().items():
            out[run] = out.get(run, np.zeros(4)) + v
        return out


def load(path: Path) -> Folder:
    config = json.loads((path / "config.json").read_text())
    planner = str(config.get("planner", path.name))
    # folders from before the record rendered with revision 1 (orbitgrasp.simulator.bullet)
    settings = {**config.get("benchmark", {}), "render_revision": config.get("render_revision", 1)}
    return Folder(path, f"{path.name} ({planner})", settings,
                  _read_rows(path / "rounds.csv", RoundRecord), _read_rows(path / "grasps.csv", AttemptRecord))


def _rates(totals: np.ndarray) -> tuple[float, float]:
    """(GSR, DR) of summed ``[successes, attempts, removed, placed]`` rows."""
    s, a, r, p = totals
    return (s / a if a else 0.0, r / p if p else 0.0)


def _pooled(rows: np.ndarray, picks: np.ndarray) -> np.ndarray:
    """``(B, 2)`` pooled (GSR, DR) of the resamples ``picks`` ``(B, R)`` of ``rows`` ``(R, 4)``."""
    s = rows[picks].sum(axis=-2)
    gsr = np.divide(s[..., 0], s[..., 1], out=np.zeros(s.shape[:-1]), where=s[..., 1] > 0)
    dr = np.divide(s[..., 2], s[..., 3], out=np.zeros(s.shape[:-1]), where=s[..., 3] > 0)
    return np.stack([gsr, dr], axis=-1)


def bootstrap_ci(rows: np.ndarray, *, resamples: int = 2000, seed: int = 0, level: float = 0.95) -> np.ndarray:
    """``[[gsr_lo, gsr_hi], [dr_lo, dr_hi]]`` of pooled rates over rounds resampled with
    replacement (``rows``: ``(R, 4)`` per-round ``[successes, attempts, removed, placed]``)."""
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(rows), size=(resamples, len(rows)))
    q = [(1 - level) / 2, 1 - (1 - level) / 2]
    return np.quantile(_pooled(rows, picks), q, axis=0).T


def paired_difference(a: Folder, b: Folder, *, resamples: int = 2000, seed: int = 0) -> dict:
    """``a - b`` in GSR and DR over the rounds both ran: the point estimate and the paired
    bootstrap 95 % CI (the same rounds resampled for both)."""
    ra, rb = a.per_round(), b.per_round()
    keys = sorted(set(ra) & set(rb))
    if not keys:
        raise ValueError(f"{a.path} and {b.path} share no rounds")
    xa = np.stack([ra[k] for k in keys])
    xb = np.stack([rb[k] for k in keys])
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(keys), size=(resamples, len(keys)))
    diff = _pooled(xa, picks) - _pooled(xb, picks)
    point = np.array(_rates(xa.sum(0))) - np.array(_rates(xb.sum(0)))
    ci = np.quantile(diff, [0.025, 0.975], axis=0).T  # (2, 2)
    return {"rounds": len(keys), "gsr": float(point[0]), "gsr_ci": ci[0].tolist(),
            "dr": float(point[1]), "dr_ci": ci[1].tolist()}


#: Quality bins of :func:`calibration` (the detector's threshold is 0.5; most executed
#: grasps of a trained model lie above 0.95, so the bins are fine there).
CALIBRATION_BINS = (0.0, 0.5, 0.8, 0.9, 0.95, 0.98, 0.99, 1.0)


def calibration(attempts: Sequence[AttemptRecord], bins: Sequence[float] = CALIBRATION_BINS) -> list[dict]:
    """Success rate of the executed grasps per bin of their predicted quality.

    Each bin ``[lo, hi)`` (the last one closed) lists its attempts and the fraction that
    succeeded; views and errors (``review``, ``no_grasp``, ``planner_error`` rows) are no
    attempts. For a well-calibrated network the rate tracks the quality; the baseline's
    score is no probability, so its bins only rank.
    """
    rows = [a for a in attempts if a.outcome not in _NOT_ATTEMPTS]
    q = np.array([a.quality for a in rows], float)
    ok = np.array([a.outcome == "success" for a in rows], bool)
    out = []
    for i, (lo, hi) in enumerate(pairwise(bins)):
        m = (q >= lo) & ((q <= hi) if i == len(bins) - 2 else (q < hi))
        n = int(m.sum())
        out.append({"lo": float(lo), "hi": float(hi), "attempts": n,
                    "success": float(ok[m].mean()) if n else float("nan")})
    return out


def _mean_std(values: list[float]) -> tuple[float, float]:
    arr = np.asarray(values, float)
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0


def _paired(a: Folder, b: Folder) -> bool:
    """Whether the two folders ran the same scenes, round for round."""
    return all(a.benchmark.get(k) == b.benchmark.get(k) for k in _SCENE_KEYS)


def _perception_differences(a: Folder, b: Folder) -> dict[str, list]:
    """``{setting: [a's, b's]}`` for the perception settings the two folders differ in
    (empty: the same first views too)."""
    values = {k: [a.benchmark.get(k), b.benchmark.get(k)] for k in _PERCEPTION_KEYS}
    return {k: v for k, v in values.items() if v[0] != v[1]}


def _pair_note(e: dict) -> str:
    """``"; same scenes, view: single vs multi"`` where only the scenes are shared, else ``""``."""
    if not e.get("differs"):
        return ""
    return "; same scenes, " + ", ".join(f"{k}: {e['differs'][k][0]} vs {e['differs'][k][1]}" for k in e["differs"])


def report(folders: Sequence[Folder], *, resamples: int = 2000) -> dict:
    """Everything :func:`compare_main` prints, as a dict (``--json``)."""
    planners = []
    for f in folders:
        runs = f.runs()
        gsr = [_rates(v)[0] for v in runs.values()]
        dr = [_rates(v)[1] for v in runs.values()]
        rows = np.stack(list(f.per_round().values())) if f.rounds else np.zeros((1, 4))
        ci = bootstrap_ci(rows, resamples=resamples)
        planners.append({
            "label": f.label, "path": str(f.path), "runs": len(runs), "rounds": len(f.rounds),
            "attempts": int(sum(r.attempts for r in f.rounds)),
            "gsr": _mean_std(gsr), "gsr_ci": ci[0].tolist(), "dr": _mean_std(dr), "dr_ci": ci[1].tolist(),
            "outcomes": dict(sorted(Counter(a.outcome for a in f.attempts).items())),
            "calibration": calibration(f.attempts),
        })
    pairs = []
    for i in range(len(folders)):
        for j in range(i + 1, len(folders)):
            a, b = folders[i], folders[j]
            entry = {"a": a.label, "b": b.label, "paired": _paired(a, b)}
            if entry["paired"]:
                entry["differs"] = _perception_differences(a, b)
                entry.update(paired_difference(a, b, resamples=resamples))
            pairs.append(entry)
    return {"planners": planners, "pairs": pairs}


def _pct1(x: float) -> float:
    return round(100 * x, 1)


def card_entry(rep: dict) -> dict:
    """A :func:`report` in a model card's form: per planner (keyed by its label) the runs,
    rounds, attempts, GSR and DR in percent with one decimal, their sample std over runs
    (only with several runs), their CIs and the outcomes; per paired pair ``"A_minus_B"``
    the rounds, the differences and their CIs in percentage points."""
    entry: dict = {}
    for p in rep["planners"]:
        row: dict = {"runs": p["runs"], "rounds": p["rounds"], "attempts": p["attempts"]}
        for metric in ("gsr", "dr"):
            mean, std = p[metric]
            row[metric] = _pct1(mean)
            if p["runs"] > 1:
                row[f"{metric}_std"] = _pct1(std)
            row[f"{metric}_ci"] = [_pct1(v) for v in p[f"{metric}_ci"]]
        row["outcomes"] = p["outcomes"]
        entry[p["label"]] = row
    for e in rep["pairs"]:
        if e["paired"]:
            entry[f"{e['a']}_minus_{e['b']}"] = {
                "rounds": e["rounds"],
                "gsr": _pct1(e["gsr"]), "gsr_ci": [_pct1(v) for v in e["gsr_ci"]],
                "dr": _pct1(e["dr"]), "dr_ci": [_pct1(v) for v in e["dr_ci"]],
                **({"differs": e["differs"]} if e.get("differs") else {}),
            }
    return entry


def write_card(card_path: Path, section: str, scene: str, entry: dict) -> None:
    """Set ``benchmark[section][scene]`` of the model card at ``card_path`` to ``entry``
    (:func:`card_entry`); the section's other keys (its protocol text, other scenes) stay."""
    card = json.loads(card_path.read_text())
    card.setdefault("benchmark", {}).setdefault(section, {})[scene] = entry
    card_path.write_text(json.dumps(card, indent=2, ensure_ascii=False) + "\n")


def _pct(x: float) -> str:
    return f"{100 * x:5.1f}"


def _std(std: float, runs: int, width: int = 0) -> str:
    """A sample std over runs in percent, or a dash for one run (where it is undefined)."""
    return f"{100 * std:.1f}".rjust(width) if runs > 1 else "–".rjust(width)


def _print(rep: dict) -> None:
    print(f"{'planner':40s} {'runs':>4} {'rounds':>6} {'GSR % (±std)':>14} {'95% CI':>13} "
          f"{'DR % (±std)':>14} {'95% CI':>13}")
    for p in rep["planners"]:
        (g, gs), (d, ds) = p["gsr"], p["dr"]
        print(f"{p['label'][:40]:40s} {p['runs']:4d} {p['rounds']:6d} {_pct(g)} ± {_std(gs, p['runs'], 5)} "
              f"[{_pct(p['gsr_ci'][0])},{_pct(p['gsr_ci'][1])}] {_pct(d)} ± {_std(ds, p['runs'], 5)} "
              f"[{_pct(p['dr_ci'][0])},{_pct(p['dr_ci'][1])}]")
    kinds = sorted({k for p in rep["planners"] for k in p["outcomes"]})
    print("\nattempts per outcome")
    print(f"{'planner':40s} " + " ".join(f"{k[:18]:>18}" for k in kinds))
    for p in rep["planners"]:
        print(f"{p['label'][:40]:40s} " + " ".join(f"{p['outcomes'].get(k, 0):18d}" for k in kinds))
    print("\nsuccess rate by predicted quality (attempts in the bin)")
    bins = rep["planners"][0]["calibration"] if rep["planners"] else []
    print(f"{'planner':40s} " + " ".join(f"{_bin(b):>14}" for b in bins))
    for p in rep["planners"]:
        print(f"{p['label'][:40]:40s} " + " ".join(f"{_rate(b):>14}" for b in p["calibration"]))
    if rep["pairs"]:
        print("\npaired differences (a - b, percentage points, over the rounds both ran)")
    for e in rep["pairs"]:
        if not e["paired"]:
            print(f"{e['a']} vs {e['b']}: not the same scenes (benchmark settings differ): no paired difference")
            continue
        print(f"{e['a']} - {e['b']} ({e['rounds']} rounds{_pair_note(e)}): GSR {_signed(e['gsr'], e['gsr_ci'])}, "
              f"DR {_signed(e['dr'], e['dr_ci'])}")
    if any(e.get("paired") for e in rep["pairs"]):
        print("(* the 95% CI excludes zero)")


def _bin(b: dict) -> str:
    return f"[{b['lo']:g}, {b['hi']:g}{']' if b['hi'] >= 1.0 else ')'}"


def _rate(b: dict) -> str:
    return "-" if not b["attempts"] else f"{100 * b['success']:.1f} ({b['attempts']})"


def _signed(v: float, ci: list[float]) -> str:
    """A paired difference in percentage points with its CI (``*``: the CI excludes zero)."""
    mark = " *" if ci[0] > 0 or ci[1] < 0 else ""
    return f"{100 * v:+.1f} [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]{mark}"


def _markdown(rep: dict) -> None:
    """The report as Markdown: one table row per folder, then the paired differences."""
    kinds = sorted({k for p in rep["planners"] for k in p["outcomes"]})
    print("| planner | runs x rounds | GSR % (mean ± std) [95 % CI] | DR % (mean ± std) [95 % CI] | attempts | "
          + " | ".join(k.replace("_", " ") for k in kinds) + " |")
    print("| --- " * (5 + len(kinds)) + "|")
    for p in rep["planners"]:
        (g, gs), (d, ds) = p["gsr"], p["dr"]
        per_run = p["rounds"] // max(p["runs"], 1)
        print(f"| {p['label']} | {p['runs']} x {per_run} | {100 * g:.1f} ± {_std(gs, p['runs'])} "
              f"[{100 * p['gsr_ci'][0]:.1f}, {100 * p['gsr_ci'][1]:.1f}] | {100 * d:.1f} ± {_std(ds, p['runs'])} "
              f"[{100 * p['dr_ci'][0]:.1f}, {100 * p['dr_ci'][1]:.1f}] | {p['attempts']} | "
              + " | ".join(str(p["outcomes"].get(k, 0)) for k in kinds) + " |")
    if rep["planners"]:
        bins = rep["planners"][0]["calibration"]
        print("\nSuccess rate % by predicted quality (attempts in the bin):\n")
        print("| planner | " + " | ".join(_bin(b) for b in bins) + " |")
        print("| --- " * (1 + len(bins)) + "|")
        for p in rep["planners"]:
            print(f"| {p['label']} | " + " | ".join(_rate(b) for b in p["calibration"]) + " |")
    paired = [e for e in rep["pairs"] if e["paired"]]
    if paired:
        print("\nPaired differences (a − b, percentage points, bootstrap 95 % CI over the rounds both ran; "
              "`*`: the CI excludes zero):\n")
    for e in paired:
        print(f"- {e['a']} − {e['b']} ({e['rounds']} rounds{_pair_note(e)}): GSR {_signed(e['gsr'], e['gsr_ci'])}, "
              f"DR {_signed(e['dr'], e['dr_ci'])}")


def _png(rep: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 0.6 * len(rep["planners"]) + 1.8), sharey=True)
    labels = [p["label"] for p in rep["planners"]]
    y = np.arange(len(labels))
    for ax, metric in zip(axes, ("gsr", "dr")):
        means = np.array([100 * p[metric][0] for p in rep["planners"]])
        lo = np.array([100 * p[f"{metric}_ci"][0] for p in rep["planners"]])
        hi = np.array([100 * p[f"{metric}_ci"][1] for p in rep["planners"]])
        ax.errorbar(means, y, xerr=[means - lo, hi - means], fmt="o", capsize=4)
        ax.set_xlim(max(0.0, lo.min() - 5.0), min(100.5, max(hi.max(), means.max()) + 2.0))
        ax.set_xlabel(f"{metric.upper()} % (bootstrap 95% CI over rounds)")
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, labels)
    axes[0].invert_yaxis()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def compare_main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="orbitgrasp benchmark compare", description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", type=Path, help="benchmark output folders (--out of each run)")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples (default 2000)")
    p.add_argument("--png", type=Path, default=None, help="also draw the rates with their CIs into this PNG")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--markdown", action="store_true", help="print the report as Markdown tables (for READMEs)")
    p.add_argument("--names", default=None,
                   help="comma-separated labels, one per folder (default: 'folder (planner)')")
    p.add_argument("--card", type=Path, default=None,
                   help="also write the results into this model card (JSON) as benchmark.SECTION.SCENE; "
                        "needs --names and --section, and folders of one scene")
    p.add_argument("--section", default=None, help="the card's benchmark section (e.g. validation, test)")
    args = p.parse_args(argv)
    if args.json and args.markdown:
        p.error("--json and --markdown exclude each other")
    names = None if args.names is None else [n.strip() for n in args.names.split(",")]
    if names is not None and (len(names) != len(args.folders) or not all(names)):
        p.error(f"--names needs {len(args.folders)} non-empty labels, one per folder, got {args.names!r}")
    if args.card is not None and (names is None or not args.section):
        p.error("--card needs --names (the card's keys) and --section")
    if args.card is not None and not args.card.is_file():
        p.error(f"--card {args.card}: no such file")
    for f in args.folders:
        if not (f / "rounds.csv").is_file() or not (f / "config.json").is_file():
            p.error(f"{f}: not a benchmark folder (no rounds.csv / config.json)")
    folders = [load(f) for f in args.folders]
    if names is not None:
        folders = [replace(f, label=n) for f, n in zip(folders, names)]
    scenes = {f.benchmark.get("scene") for f in folders}
    if args.card is not None and len(scenes) != 1:
        p.error(f"--card needs folders of one scene, got {sorted(map(str, scenes))}")
    rep = report(folders, resamples=args.resamples)
    if args.card is not None:
        write_card(args.card, args.section, str(scenes.pop()), card_entry(rep))
    if args.json:
        print(json.dumps(rep, indent=2))
    elif args.markdown:
        _markdown(rep)
    else:
        _print(rep)
    if args.png is not None:
        _png(rep, args.png)
    return 0 if all(not math.isnan(pl["gsr"][0]) for pl in rep["planners"]) else 1

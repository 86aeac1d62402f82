"""Training the grasp-quality network on a bundle: BCE on orbit logits, resumable.

Recipe (brief, section 1): binary cross-entropy of ``f_p(approach)`` against the label,
positives and negatives balanced per neighbourhood (each class's mean loss weighted
one half); AdamW (lr 1e-4, weight decay 3e-4), a linear warm-up then a cosine schedule to
1% of the learning rate; gradient-norm clipping; dropout as configured in the preset.

Resumable and reproducible: the example order of epoch ``e`` comes from ``(seed, e)``,
each step's augmentation from ``(seed, step)`` (numpy generators made for the purpose;
no global numpy or Python random state is used), and the checkpoint holds the model,
optimizer, scheduler, step and torch's RNG states -- the CPU generator and, on CUDA, the
device's, which draws the dropout masks there -- so a run killed and resumed reaches the
same weights as an unbroken one. Checkpoints are written atomically (temporary file,
fsync, rename, fsync of the folder) every ``checkpoint_minutes`` and at exit (also on
SIGINT/SIGTERM), and read back with ``torch.load(weights_only=True)`` (tensors, numbers
and strings only).

Outputs in the run folder: ``checkpoint.pt``, ``log.csv`` (one row per logged step and
per validation; on resume the rows after the checkpoint's step are dropped, since the
resumed run writes them again), ``curves.png`` (with matplotlib), ``model.safetensors``
(the final weights with a model card in its metadata), ``card.json`` (the card with
the file's ``sha256`` and the ``tensor_sha256`` of its tensors alone, which a resumed
run shares with an unbroken one although the cards' ``wall_s`` differ), and
``best.safetensors`` / ``best.json``: the weights of the validation with the best AP so
far (model selection on the validation scenes, never on benchmark objects).
"""

from __future__ import annotations

import csv
import itertools
import json
import logging
import math
import os
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from orbitgrasp.model.config import DEFAULT_PRESET, config_to_dict, get_preset
from orbitgrasp.model.cpu import PRECISIONS, cpu_info, resolve_precision
from orbitgrasp.model.data.bundle import TrainingBundle
from orbitgrasp.model.network import GraspQualityNet
from orbitgrasp.model.nn import dropout_generator
from orbitgrasp.model.orbit import orbit_logits
from orbitgrasp.model.parallel import map_in_threads
from orbitgrasp.model.weights_io import load_weights, save_weights, sha256_file, tensor_checksum

from .dataset import Example, build_examples, feasible_mask, rotate_about_z, split_scenes

__all__ = ["TrainConfig", "Trainer", "average_precision", "balanced_bce"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Settings of a training run (defaults: the reference recipe, CPU)."""

    preset: str = DEFAULT_PRESET
    steps: int = 2000
    batch_size: int = 1  # neighbourhoods per optimizer step
    lr: float = 1e-4
    weight_decay: float = 3e-4
    warmup_steps: int = 50
    final_lr_fraction: float = 0.01
    grad_clip: float = 1.0
    val_fraction: float = 0.1
    # the first split_prefix scenes are split as a bundle of that many scenes, the rest on
    # their own (split_scenes): a bundle grown from an earlier one keeps its held-out scenes
    split_prefix: int | None = None
    val_every: int = 200
    log_every: int = 10
    checkpoint_minutes: float = 5.0
    augment: bool = True
    # "feasible": only grasps the detector can output (not table-rejected, not upward);
    # "all": every label, as the reference trains.
    targets: str = "feasible"
    seed: int = 0
    device: str = "cpu"
    amp: bool = True  # bf16 autocast on CUDA (ignored on CPU)
    threads: int | None = None  # torch intra-op threads on CPU (None: torch's default)
    # CPU threads that share each step, each with batch_size / data_parallel neighbourhoods
    # and one torch thread (its own forward and backward; the gradients add up): on a few
    # cores the default preset's small operations share cores this way, not through
    # torch's intra-op threads. Each thread's dropout masks come from a generator seeded
    # by (seed, step, thread), so results do not depend on timing. Needs recompute "none".
    data_parallel: int = 1
    # per-edge matmuls of the attention in "fp32" or "bf16" (node features, norms and sums
    # stay float32); "auto": bf16 where the hardware has bf16 matmuls (AMX / AVX512-BF16 on
    # CPU, a bf16 GPU), else fp32 (orbitgrasp.model.cpu.resolve_precision)
    edge_dtype: str = "auto"
    # attention blocks recomputed in the backward pass (GraspQualityNet.set_checkpointing):
    # "none", "sampling" or "all", trading time for memory
    recompute: str = "none"
    # weights (.safetensors) to start from instead of the seed's random initialisation:
    # fine-tuning, e.g. a model for another gripper from the default's weights; the file's
    # network must be the preset's
    init: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def balanced_bce(logits: Tensor, labels: Tensor) -> Tensor:
    """Mean BCE with each present class's mean weighted equally."""
    loss = F.binary_cross_entropy_with_logits(logits, labels, reduction="none")
    pos = labels > 0.5
    parts = [loss[m].mean() for m in (pos, ~pos) if bool(m.any())]
    return torch.stack(parts).mean()


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the precision-recall curve (mean precision at each positive, ranked)."""
    labels = labels.astype(bool)
    if not labels.any():
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    hits = labels[order]
    precision = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    return float(precision[hits].mean())


def example_logits(
    model: GraspQualityNet, examples: list[Example], device: torch.device, *, amp: bool = False
) -> tuple[list[Tensor], list[Tensor]]:
    """One ragged forward over ``examples``: per example, its grasps' orbit logits ``(G,)``
    and labels ``(G,)`` (``amp``: bf16 autocast, on CUDA only)."""
    points = torch.cat([e.points for e in examples]).to(device)
    normals = torch.cat([e.normals for e in examples]).to(device)
    sizes = [len(e.points) for e in examples]
    batch = torch.repeat_interleave(torch.arange(len(examples), device=device), torch.tensor(sizes, device=device))
    starts = [0, *itertools.accumulate(sizes)][:-1]
    rows = [start + e.rows.to(device) for e, start in zip(examples, starts)]
    # only the labelled rows are computed: the finest level's last blocks run where they depend
    needed = torch.zeros(points.shape[0], dtype=torch.bool, device=device)
    needed[torch.cat(rows)] = True
    use_amp = amp and device.type == "cuda"
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_amp):
        coeffs = model(points, normals, batch, needed=needed)
    coeffs = coeffs.float()
    logits, labels = [], []
    for e, r in zip(examples, rows):
        c = coeffs[r]  # (G, K)
        logits.append(orbit_logits(c, e.approaches.to(device)[:, None, :]).squeeze(1))
        labels.append(e.labels.to(device))
    return logits, labels


@torch.no_grad()
def evaluate(
    model: GraspQualityNet, examples: list[Example], device: torch.device, *, amp: bool = False
) -> dict[str, float]:
    """Balanced loss, accuracy, balanced accuracy and average precision of ``model`` (put in
    eval mode) over the grasps of ``examples``, one example per forward; ``{}`` without
    examples. Keys: ``val_loss``, ``val_accuracy``, ``val_balanced_accuracy``, ``val_ap``,
    ``val_positive_rate``."""
    if not examples:
        return {}
    model.eval()
    losses, scores, labels = [], [], []
    for e in examples:
        (lg,), (lb,) = example_logits(model, [e], device, amp=amp)
        losses.append(float(balanced_bce(lg, lb)))
        scores.append(lg.cpu().numpy())
        labels.append(lb.cpu().numpy())
    s, y = np.concatenate(scores), np.concatenate(labels)
    pos = y > 0.5
    acc_pos = float(((s > 0) == pos)[pos].mean()) if pos.any() else float("nan")
    acc_neg = float(((s > 0) == pos)[~pos].mean()) if (~pos).any() else float("nan")
    return {
        "val_loss": float(np.mean(losses)),
        "val_accuracy": float(((s > 0) == pos).mean()),
        "val_balanced_accuracy": float(np.nanmean([acc_pos, acc_neg])),
        "val_ap": average_precision(s, y),
        "val_positive_rate": float(pos.mean()),
    }


def _split(
    bundle: TrainingBundle, val_fraction: float, seed: int, targets: str, prefix: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(train scenes, held-out scenes, grasp mask or None)`` of a run with these settings."""
    if targets not in ("feasible", "all"):
        raise ValueError(f"targets must be 'feasible' or 'all', got {targets!r}")
    use = feasible_mask(bundle) if targets == "feasible" else None
    return (*split_scenes(bundle.num_scenes, val_fraction, seed, prefix=prefix), use)


def held_out_examples(
    bundle: TrainingBundle,
    *,
    val_fraction: float = 0.1,
    seed: int = 0,
    targets: str = "feasible",
    split_prefix: int | None = None,
) -> list[Example]:
    """The validation examples a :class:`Trainer` with these settings holds out of ``bundle``
    (the same scenes and grasps), to score other weights on them."""
    _, val_scenes, use = _split(bundle, val_fraction, seed, targets, split_prefix)
    return build_examples(bundle, val_scenes, grasps=use)


def _lr_lambda(config: TrainConfig):
    def f(step: int) -> float:
        if step < config.warmup_steps:
            return (step + 1) / config.warmup_steps
        span = max(1, config.steps - config.warmup_steps)
        t = min(1.0, (step - config.warmup_steps) / span)
        lo = config.final_lr_fraction
        return lo + (1.0 - lo) * 0.5 * (1.0 + math.cos(math.pi * t))

    return f


class Trainer:
    """One training run in ``out`` (created; resumed if it holds a checkpoint).

    Args:
        bundle: the data (clouds and grasps).
        out: the run folder.
        config: settings; when resuming, they must equal the checkpoint's.
    """

    def __init__(self, bundle: TrainingBundle, out: Path, config: TrainConfig = TrainConfig()) -> None:
        self.config = config
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.device = torch.device(config.device)
        if config.data_parallel < 1 or config.batch_size % config.data_parallel:
            raise ValueError(f"data_parallel ({config.data_parallel}) must be >= 1 and divide batch_size "
                             f"({config.batch_size})")
        if config.data_parallel > 1 and (self.device.type != "cpu" or config.recompute != "none"):
            raise ValueError("data_parallel > 1 is for CPU training without recomputation (recompute 'none'): "
                             "a recomputed block would redraw its dropout masks from the global generator")
        if config.data_parallel > 1:
            if config.threads not in (None, 1):
                log.warning("data_parallel %d: torch runs one intra-op thread per worker, not %d",
                            config.data_parallel, config.threads)
            torch.set_num_threads(1)
        elif config.threads:
            torch.set_num_threads(config.threads)
        if config.edge_dtype not in PRECISIONS:
            raise ValueError(f"edge_dtype must be one of {', '.join(PRECISIONS)}, got {config.edge_dtype!r}")
        #: the edge precision this run uses ("auto" resolved on this machine)
        self.edge_precision = resolve_precision(config.edge_dtype, self.device)
        train_scenes, val_scenes, use = _split(bundle, config.val_fraction, config.seed, config.targets,
                                               config.split_prefix)
        self.train_examples = build_examples(bundle, train_scenes, grasps=use)
        self.val_examples = build_examples(bundle, val_scenes, grasps=use)
        if not self.train_examples:
            raise ValueError("no training examples: the bundle has no labelled grasps in any inner ball")
        self.data_info = {
            "scenes": bundle.num_scenes,
            "train_scenes": len(train_scenes),
            "val_scenes": len(val_scenes),
            "labels": len(bundle.label),
            "positives": int(bundle.label.sum()),
            "train_examples": len(self.train_examples),
            "val_examples": len(self.val_examples),
            "train_grasps": int(sum(len(e.labels) for e in self.train_examples)),
            "gripper": bundle_gripper(bundle),
            "fingerprint": bundle.fingerprint(),
        }
        torch.manual_seed(config.seed)
        self.model = GraspQualityNet(get_preset(config.preset)).to(self.device)
        self.init_info: dict[str, str] | None = None
        if config.init is not None:
            self.init_info = self._load_init(Path(config.init))
        self.model.set_edge_dtype(torch.bfloat16 if self.edge_precision == "bf16" else None)
        self.model.set_checkpointing(config.recompute)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, _lr_lambda(config))
        self.step = 0
        self.elapsed_s = 0.0
        #: the best validation AP so far and its step (``best.safetensors`` holds those weights)
        self.best_ap, self.best_step = -1.0, -1
        self._stop = False
        if (self.out / "checkpoint.pt").exists():
            self._load_checkpoint()

    def _load_init(self, path: Path) -> dict[str, str]:
        """Copy the weights at ``path`` into the model; returns their name and checksums.

        Raises:
            ValueError: the file's network is not this run's preset.
        """
        network, meta = load_weights(path)
        if config_to_dict(network.config) != config_to_dict(self.model.config):
            raise ValueError(f"--init {path}: its network is not the {self.config.preset} preset's")
        self.model.load_state_dict(network.state_dict())
        return {"path": str(path), "name": meta.get("name", path.stem), "version": meta.get("version", "unknown"),
                "sha256": sha256_file(path), "tensor_sha256": tensor_checksum(path)}

    # -- checkpoints ------------------------------------------------------------------
    def _checkpoint_state(self) -> dict[str, Any]:
        state = {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step,
            "elapsed_s": self.elapsed_s,
            "best_ap": self.best_ap,
            "best_step": self.best_step,
            "data_fingerprint": self.data_info["fingerprint"],
            "torch_rng": torch.get_rng_state(),
            "config": json.dumps(self.config.to_dict(), sort_keys=True),
        }
        if self.device.type == "cuda":
            state["cuda_rng"] = torch.cuda.get_rng_state(self.device)  # uint8 tensor
        return state

    def save_checkpoint(self) -> None:
        """Write ``checkpoint.pt`` atomically and durably: a crash leaves the old or the new one."""
        state = self._checkpoint_state()
        _write_durably(self.out / "checkpoint.pt", lambda f: torch.save(state, f), binary=True)

    def _load_checkpoint(self) -> None:
        state = torch.load(self.out / "checkpoint.pt", map_location=self.device, weights_only=True)
        saved = json.loads(state["config"])
        mine, defaults = self.config.to_dict(), TrainConfig().to_dict()
        ignore = {"device", "threads", "checkpoint_minutes", "log_every", "amp", "recompute", "edge_dtype"}
        # a setting added since the checkpoint was written had its default there
        diff = {k for k in mine if k not in ignore and saved.get(k, defaults[k]) != mine[k]}
        if diff:
            raise ValueError(f"{self.out} holds a run with different settings: {sorted(diff)}")
        theirs = state.get("data_fingerprint")
        if theirs is None:  # checkpoints from before the record
            log.warning("%s: the checkpoint does not record its bundle; resuming on this one unchecked", self.out)
        elif theirs != self.data_info["fingerprint"]:
            raise ValueError(f"{self.out} holds a run on another bundle (fingerprint {theirs[:12]}, this one "
                             f"{self.data_info['fingerprint'][:12]}): the scene split would differ; use another --out")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        self.elapsed_s = float(state["elapsed_s"])
        self.best_ap = float(state.get("best_ap", -1.0))
        self.best_step = int(state.get("best_step", -1))
        torch.set_rng_state(state["torch_rng"].cpu())
        if self.device.type == "cuda":
            if "cuda_rng" in state:
                torch.cuda.set_rng_state(state["cuda_rng"].cpu(), self.device)
            else:
                log.warning("%s: the checkpoint has no CUDA RNG state (saved on CPU or by an older version): "
                            "dropout masks after the resume differ from an unbroken run's", self.out)
        log.info("resumed %s at step %d", self.out, self.step)

    # -- one step ---------------------------------------------------------------------
    def _examples_for_step(self, step: int) -> list[Example]:
        n, b = len(self.train_examples), self.config.batch_size
        out = []
        for i in range(step * b, step * b + b):
            epoch, pos = divmod(i, n)
            order = np.random.default_rng([self.config.seed, epoch]).permutation(n)
            ex = self.train_examples[int(order[pos])]
            if self.config.augment:
                angle = float(np.random.default_rng([self.config.seed, 1, i]).uniform(0.0, 2.0 * math.pi))
                ex = rotate_about_z(ex, angle)
            out.append(ex)
        return out

    def _forward(self, examples: list[Example]) -> tuple[list[Tensor], list[Tensor]]:
        return example_logits(self.model, examples, self.device, amp=self.config.amp)

    def _backward_group(self, examples: list[Example], group: int) -> tuple[Tensor, list[Tensor], list[Tensor]]:
        """Forward and backward of one data-parallel group (in its own thread): its share of
        the step's loss (the mean over the whole batch), its logits and labels."""
        seed = np.random.default_rng([self.config.seed, 2, self.step, group]).integers(2**63)
        with torch.enable_grad(), dropout_generator(torch.Generator().manual_seed(int(seed))):
            logits, labels = self._forward(examples)
            loss = torch.stack([balanced_bce(lg, lb) for lg, lb in zip(logits, labels)]).sum()
            loss = loss / self.config.batch_size
            loss.backward()
        return loss.detach(), [lg.detach() for lg in logits], labels

    def train_step(self) -> dict[str, float]:
        self.model.train()
        examples = self._examples_for_step(self.step)
        self.optimizer.zero_grad(set_to_none=True)
        if self.config.data_parallel == 1:
            logits, labels = self._forward(examples)
            loss = torch.stack([balanced_bce(lg, lb) for lg, lb in zip(logits, labels)]).mean()
            loss.backward()
        else:
            share = self.config.batch_size // self.config.data_parallel
            groups = [examples[i : i + share] for i in range(0, len(examples), share)]
            parts = map_in_threads(lambda job: self._backward_group(*job), [(g, j) for j, g in enumerate(groups)],
                                   len(groups), "train")
            loss = torch.stack([p[0] for p in parts]).sum()
            logits = [lg for p in parts for lg in p[1]]
            labels = [lb for p in parts for lb in p[2]]
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        with torch.no_grad():
            lg, lb = torch.cat(logits), torch.cat(labels)
            acc = ((lg > 0).float() == lb).float().mean()
        return {"loss": loss.item(), "accuracy": acc.item(), "grad_norm": grad_norm.item()}

    def validate(self) -> dict[str, float]:
        """Balanced loss, accuracy and average precision over the validation grasps."""
        return evaluate(self.model, self.val_examples, self.device, amp=self.config.amp)

    # -- the loop ---------------------------------------------------------------------
    def _request_stop(self, signum: int, frame: object) -> None:
        log.warning("signal %d: checkpointing and stopping after this step", signum)
        self._stop = True

    def fit(self, *, progress: bool = True, max_steps: int | None = None) -> dict[str, Any]:
        """Train until ``config.steps`` (or ``max_steps`` more steps); returns the final card."""
        cfg = self.config
        target = cfg.steps if max_steps is None else min(cfg.steps, self.step + max_steps)
        log_path = self.out / "log.csv"
        fields = ["step", "elapsed_s", "lr", "loss", "accuracy", "grad_norm",
                  "val_loss", "val_accuracy", "val_balanced_accuracy", "val_ap", "val_positive_rate"]
        new_log = not log_path.exists()
        if not new_log:
            _truncate_log(log_path, self.step)
        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                previous[sig] = signal.signal(sig, self._request_stop)
            except ValueError:  # not the main thread
                pass
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=self.step, desc="train", unit="step", disable=not progress, dynamic_ncols=True)
        last_ckpt = time.monotonic()
        window: list[dict[str, float]] = []
        try:
            with log_path.open("a", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
                if new_log:
                    writer.writeheader()
                while self.step < target and not self._stop:
                    t0 = time.perf_counter()
                    metrics = self.train_step()
                    self.elapsed_s += time.perf_counter() - t0
                    window.append(metrics)
                    bar.update(1)
                    row: dict[str, Any] = {}
                    if self.step % cfg.log_every == 0 or self.step == target:
                        row = {k: float(np.mean([m[k] for m in window])) for k in window[0]}
                        window.clear()
                        bar.set_postfix(loss=f"{row['loss']:.3f}", acc=f"{row['accuracy']:.3f}")
                    if self.step % cfg.val_every == 0 or self.step == cfg.steps:
                        val = self.validate()
                        row.update(val)
                        if val.get("val_ap", float("nan")) > self.best_ap:
                            self.best_ap, self.best_step = float(val["val_ap"]), self.step
                            self.export(val, name="best")
                    if row:
                        row.update(step=self.step, elapsed_s=round(self.elapsed_s, 3), lr=self.scheduler.get_last_lr()[0])
                        writer.writerow(row)
                        f.flush()
                    if time.monotonic() - last_ckpt > 60.0 * cfg.checkpoint_minutes:
                        self.save_checkpoint()
                        last_ckpt = time.monotonic()
        finally:
            bar.close()
            self.save_checkpoint()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        card = self.export()
        plot_curves(log_path, self.out / "curves.png")
        return card

    def export(self, val: dict[str, float] | None = None, *, name: str = "model") -> dict[str, Any]:
        """Write ``<name>.safetensors`` and its card (``card.json`` for ``model``, else
        ``<name>.json``) for the current weights; ``val``: their validation figures
        (default: computed now). ``fit`` writes ``model`` (the last step) at the end and
        ``best`` (the step with the best validation AP so far) after each validation."""
        val = self.validate() if val is None else val
        card: dict[str, Any] = {
            "name": f"orbitgrasp-{self.config.preset}",
            "version": f"step-{self.step}",
            "preset": self.config.preset,
            "parameters": self.model.num_parameters(),
            "config": config_to_dict(self.model.config),
            "training": {**self.config.to_dict(), "edge_precision": self.edge_precision, "steps_done": self.step, "wall_s": round(self.elapsed_s, 1),
                         "best_step": self.best_step, "best_val_ap": self.best_ap,
                         "hardware": _hardware(self.device, self.config.data_parallel)},
            "gripper": self.data_info["gripper"],
            "data": self.data_info,
            "init": self.init_info,
            "validation": val,
        }
        meta = {"name": card["name"], "version": card["version"], "card": json.dumps(card, sort_keys=True)}
        path = save_weights(self.model, self.out / f"{name}.safetensors", metadata=meta)
        card["sha256"] = sha256_file(path)
        card["tensor_sha256"] = tensor_checksum(path)
        card_name = "card.json" if name == "model" else f"{name}.json"
        (self.out / card_name).write_text(json.dumps(card, indent=2) + "\n")
        return card


def bundle_gripper(bundle: TrainingBundle) -> str:
    """The gripper preset a bundle's labels are for (``panda`` for bundles made before
    ``prepare`` recorded it).

    Raises:
        ValueError: the bundle mixes grippers.
    """
    names = {str(s.get("gripper", "panda")) for s in bundle.scenes}
    if len(names) > 1:
        raise ValueError(f"the bundle mixes labels of different grippers: {', '.join(sorted(names))}")
    return names.pop() if names else "panda"


def _write_durably(path: Path, write: Callable[[IO[Any]], object], *, binary: bool) -> None:
    """Write ``path`` through ``write(file)`` into a temporary file, fsync it, rename it over
    ``path`` and fsync the folder: after a crash ``path`` is the old file or the new one."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") if binary else tmp.open("w", newline="") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _truncate_log(log_csv: Path, step: int) -> None:
    """Drop the rows of ``log_csv`` logged after ``step`` (a resumed run logs them again)."""
    with log_csv.open(newline="") as f:
        lines = list(csv.reader(f))
    if not lines:
        return
    header, rows = lines[0], lines[1:]
    col = header.index("step")
    # (a row cut short by a kill has fewer fields: dropped too)
    keep = [r for r in rows if len(r) == len(header) and int(float(r[col])) <= step]
    if len(keep) == len(rows):
        return
    _write_durably(log_csv, lambda f: csv.writer(f).writerows([header, *keep]), binary=False)
    log.info("%s: dropped %d rows after step %d", log_csv, len(rows) - len(keep), step)


def _hardware(device: torch.device, data_parallel: int = 1) -> str:
    """What trained: the GPU's name, or the CPU's threads and :meth:`CpuInfo.describe`."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    workers = f"{data_parallel} data-parallel workers of " if data_parallel > 1 else ""
    n = torch.get_num_threads()
    return f"cpu, {workers}{n} thread{'' if n == 1 else 's'}: {cpu_info().describe()}"


def plot_curves(log_csv: Path, png: Path) -> bool:
    """Loss and accuracy against step (train and validation) as a PNG; False without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed: no %s", png)
        return False
    rows = list(csv.DictReader(log_csv.open()))

    def series(key: str) -> tuple[list[float], list[float]]:
        pts = [(float(r["step"]), float(r[key])) for r in rows if r.get(key) not in (None, "")]
        return [p[0] for p in pts], [p[1] for p in pts]

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, keys, title in (
        (axes[0], ("loss", "val_loss"), "balanced BCE"),
        (axes[1], ("accuracy", "val_balanced_accuracy"), "accuracy"),
        (axes[2], ("val_ap",), "validation average precision"),
    ):
        for k in keys:
            x, y = series(k)
            if x:
                ax.plot(x, y, label=k, marker="." if k.startswith("val") else None)
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return True


def resume_config(out: Path, **overrides: Any) -> TrainConfig:
    """The settings of the run in ``out`` (from its checkpoint), with ``overrides``."""
    state = torch.load(Path(out) / "checkpoint.pt", map_location="cpu", weights_only=True)
    return replace(TrainConfig(**json.loads(state["config"])), **overrides)

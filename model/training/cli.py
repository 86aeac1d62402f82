"""``orbitgrasp train``: one self-contained command from a bundle to weights and a log;
``orbitgrasp evaluate``: several weights scored on one bundle's held-out grasps."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

from .trainer import TrainConfig

__all__ = ["evaluate_main", "evaluate_parser", "main", "parser"]

_SPLIT_PREFIX = ("split the first N scenes as a bundle of N scenes, the rest on their own: a bundle grown "
                 "from an earlier one (prepare --data OLD.npz NEW) then holds out what a run on OLD held out")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="orbitgrasp train",
        description="Train the grasp-quality network on a bundle (orbitgrasp prepare makes one). "
        "Rerun the same command to resume from the run folder's checkpoint.",
    )
    p.add_argument("--data", type=Path, required=True, help="training bundle (.npz)")
    p.add_argument("--out", type=Path, required=True, help="run folder (checkpoint, log.csv, curves.png, weights)")
    d = TrainConfig()
    p.add_argument("--preset", default=d.preset)
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="neighbourhoods per step")
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--warmup-steps", type=int, default=d.warmup_steps)
    p.add_argument("--val-fraction", type=float, default=d.val_fraction)
    p.add_argument("--split-prefix", type=int, default=None, metavar="N", help=_SPLIT_PREFIX)
    p.add_argument("--val-every", type=int, default=d.val_every)
    p.add_argument("--log-every", type=int, default=d.log_every)
    p.add_argument("--checkpoint-minutes", type=float, default=d.checkpoint_minutes)
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--targets", choices=["feasible", "all"], default=d.targets,
                   help="train on the grasps the detector can output (default) or on every label")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--device", default="cuda" if _cuda() else "cpu")
    p.add_argument("--threads", type=int, default=None, help="CPU threads for torch")
    p.add_argument("--data-parallel", type=int, default=d.data_parallel, metavar="N",
                   help="CPU threads that share each step, each with batch-size / N neighbourhoods and one "
                   "torch thread (on a few cores faster than torch's own threads for the default preset; "
                   "needs --recompute none)")
    p.add_argument("--edge-dtype", choices=["auto", "fp32", "bf16"], default=d.edge_dtype,
                   help="dtype of the attention's per-edge matmuls (auto: bf16 where the CPU has AMX or "
                   "AVX512-BF16 or the GPU supports it, else fp32)")
    p.add_argument("--recompute", choices=["none", "sampling", "all"], default=d.recompute,
                   help="attention blocks recomputed in the backward pass (less memory, more time)")
    p.add_argument("--init", default=None, metavar="WEIGHTS",
                   help="start from these weights (.safetensors of the same preset) instead of a random "
                   "initialisation: fine-tuning")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many more steps (resume later)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from orbitgrasp.model.data.bundle import TrainingBundle

    from .trainer import Trainer

    if args.device == "cpu":
        from orbitgrasp.model.network import configure_cpu_allocator

        configure_cpu_allocator()  # large tensors stay on the heap: no page faults per step
    names = {f.name for f in fields(TrainConfig)}
    values = {k: v for k, v in vars(args).items() if k in names}
    config = TrainConfig(**values, augment=not args.no_augment)
    bundle = TrainingBundle.load(args.data)
    trainer = Trainer(bundle, args.out, config)
    if trainer.device.type == "cpu":
        from orbitgrasp.model.cpu import cpu_info

        print(f"cpu: {cpu_info().describe()}; edge precision {trainer.edge_precision} ({config.edge_dtype})",
              file=sys.stderr)
    info = trainer.data_info
    print(f"data: {args.data}, {info['scenes']} scenes ({info['train_scenes']} train, {info['val_scenes']} held out), "
          f"{info['labels']} labels, fingerprint {info['fingerprint']}; "
          f"{'resuming at step ' + str(trainer.step) if trainer.step else 'new run'} in {args.out}", file=sys.stderr)
    card = trainer.fit(progress=not args.no_progress, max_steps=args.max_steps)
    print(json.dumps({"step": card["training"]["steps_done"], "validation": card["validation"],
                      "weights": str(args.out / "model.safetensors"), "sha256": card["sha256"],
                      "tensor_sha256": card["tensor_sha256"]}, indent=2))
    return 0


def evaluate_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    p = argparse.ArgumentParser(
        prog="orbitgrasp evaluate",
        description="Score weights on the held-out scenes of a bundle (the scenes `orbitgrasp train` "
        "holds out with the same --val-fraction and --seed): loss, accuracy and average precision "
        "over the same grasps for every weights file, so the figures pair.",
    )
    p.add_argument("--data", type=Path, required=True, help="bundle (.npz)")
    p.add_argument("weights", type=Path, nargs="+", help="weights files (.safetensors)")
    p.add_argument("--val-fraction", type=float, default=d.val_fraction)
    p.add_argument("--seed", type=int, default=d.seed, help="the training run's seed (it picks the scenes)")
    p.add_argument("--split-prefix", type=int, default=None, metavar="N", help=_SPLIT_PREFIX)
    p.add_argument("--targets", choices=["feasible", "all"], default=d.targets)
    p.add_argument("--threads", type=int, default=None, help="CPU threads for torch (default: torch's)")
    p.add_argument("--by-kind", action="store_true",
                   help="also score the held-out scenes of each kind (pile, packed) on their own")
    p.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    return p


def evaluate_main(argv: Sequence[str] | None = None) -> int:
    args = evaluate_parser().parse_args(argv)
    import torch

    from orbitgrasp.model.data.bundle import TrainingBundle
    from orbitgrasp.model.network import configure_cpu_allocator
    from orbitgrasp.model.weights_io import load_weights

    from .trainer import evaluate, held_out_examples

    configure_cpu_allocator()
    if args.threads:
        torch.set_num_threads(args.threads)
    bundle = TrainingBundle.load(args.data)
    examples = held_out_examples(bundle, val_fraction=args.val_fraction, seed=args.seed, targets=args.targets,
                                 split_prefix=args.split_prefix)
    if not examples:
        print(f"{args.data}: no held-out grasps with --val-fraction {args.val_fraction}", file=sys.stderr)
        return 1
    grasps = int(sum(len(e.labels) for e in examples))
    groups = {"all": examples}
    if args.by_kind:
        for e in examples:
            groups.setdefault(str(bundle.scenes[e.scene].get("kind", "?")), []).append(e)
    results: dict[str, dict[str, dict[str, float]]] = {}
    for path in args.weights:
        model, _ = load_weights(path)
        results[str(path)] = {name: evaluate(model, group, torch.device("cpu")) for name, group in groups.items()}
    if args.json:
        sizes = {name: len(group) for name, group in groups.items()}
        flat = {p: (r["all"] if not args.by_kind else r) for p, r in results.items()}
        print(json.dumps({"data": str(args.data), "examples": len(examples), "grasps": grasps,
                          **({"examples_by_kind": sizes} if args.by_kind else {}), "results": flat}, indent=2))
        return 0
    rate = next(iter(results.values()))["all"]["val_positive_rate"]
    print(f"{args.data}: {len(examples)} held-out neighbourhoods, {grasps} grasps, positive rate {rate:.3f}")
    print("| weights | scenes | neighbourhoods | AP | balanced accuracy | accuracy | loss |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for path, by_group in results.items():
        for name, r in by_group.items():
            print(f"| {path} | {name} | {len(groups[name])} | {r['val_ap']:.3f} | {r['val_balanced_accuracy']:.3f} "
                  f"| {r['val_accuracy']:.3f} | {r['val_loss']:.3f} |")
    return 0

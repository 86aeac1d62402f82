"""Training: bundle round trip, examples, balanced loss, AP, learning, exact resume (weights,
RNG states, log), checksums of the exported weights."""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from orbitgrasp.model.cloud import NeighbourhoodConfig, PreprocessConfig, preprocess
from orbitgrasp.model.data.bundle import TrainingBundle
from orbitgrasp.model.orbit import orbit_directions
from orbitgrasp.model.synthetic import synthetic_depth_scene
from orbitgrasp.model.training import (
    TrainConfig,
    Trainer,
    average_precision,
    balanced_bce,
    build_examples,
    split_scenes,
)
from orbitgrasp.model.weights_io import load_weights, sha256_file, tensor_checksum


def _bundle(num_scenes: int = 3, contacts: int = 12, orientations: int = 8) -> TrainingBundle:
    """Synthetic depth scenes with a learnable rule: grasps approaching downwards succeed."""
    parts = []
    for s in range(num_scenes):
        scene = synthetic_depth_scene(seed=s)
        cloud = preprocess(scene.points, camera_position=scene.camera_position, config=PreprocessConfig.benchmark())
        rng = np.random.default_rng(s)
        high = np.flatnonzero(cloud.points[:, 2] > 0.07)
        rows = rng.choice(high, size=contacts, replace=False)
        n = torch.from_numpy(cloud.normals[rows]).double()
        a = orbit_directions(n, orientations, generator=torch.Generator().manual_seed(s)).reshape(-1, 3).numpy()
        g = len(a)
        parts.append(
            TrainingBundle(
                points=cloud.points, normals=cloud.normals, offsets=np.array([0, len(cloud.points)]),
                grasp_scene=np.zeros(g, np.int32), grasp_row=np.repeat(rows, orientations).astype(np.int32),
                grasp_object=np.zeros(g, np.int16), approach=a, label=(a[:, 2] < -0.3).astype(np.uint8),
                reason=np.where(a[:, 2] < -0.3, 0, 3).astype(np.uint8),
                scenes=[{"id": s, "kind": "synthetic", "view": "single", "source": "test"}],
            )
        )
    return TrainingBundle.concatenate(parts)


@pytest.fixture(scope="module")
def bundle() -> TrainingBundle:
    return _bundle()


def test_bundle_round_trip_and_validation(tmp_path: Path, bundle: TrainingBundle) -> None:
    bundle.save(tmp_path / "b.npz")
    back = TrainingBundle.load(tmp_path / "b.npz")
    assert back.num_scenes == 3 and back.scenes[1]["id"] == 1
    np.testing.assert_array_equal(back.points, bundle.points)
    np.testing.assert_array_equal(back.grasp_row, bundle.grasp_row)
    with pytest.raises(ValueError, match="grasp_row"):
        replace(bundle, grasp_row=bundle.grasp_row + 10**6)


def test_examples_are_object_centred_neighbourhoods(bundle: TrainingBundle) -> None:
    train, val = split_scenes(bundle.num_scenes, 0.34, seed=0)
    assert len(val) == 1 and set(train) | set(val) == {0, 1, 2} and not set(train) & set(val)
    examples = build_examples(bundle, np.arange(bundle.num_scenes))
    assert len(examples) == 3
    for e in examples:
        assert 600 <= len(e.points) <= 900
        assert e.rows.max() < len(e.points) and len(e.rows) == len(e.labels) == len(e.approaches)
        # Points are mean-centred; each grasp's contact normal is perpendicular to its approach.
        assert e.points.mean(0).abs().max() < 1e-4
        assert (e.normals[e.rows] * e.approaches).sum(1).abs().max() < 1e-4


def test_a_grown_bundle_with_the_split_prefix_keeps_the_earlier_held_out_scenes() -> None:
    """344 scenes split as before, 96 added after them: the held-out scenes of the 344 stay
    held out and nothing trained on stays in training; the added ones are split on their own."""
    old_train, old_val = split_scenes(344, 0.1, seed=0)
    train, val = split_scenes(440, 0.1, seed=0, prefix=344)
    np.testing.assert_array_equal(val[val < 344], old_val)
    np.testing.assert_array_equal(train[train < 344], old_train)
    add_train, add_val = split_scenes(96, 0.1, seed=0)
    np.testing.assert_array_equal(val[val >= 344], add_val + 344)
    np.testing.assert_array_equal(train[train >= 344], add_train + 344)
    assert not set(train) & set(val) and len(train) + len(val) == 440
    # without a prefix the same bundle mixes them (the reason for the option)
    _, mixed = split_scenes(440, 0.1, seed=0)
    assert set(mixed[mixed < 344]) != set(old_val)
    same_train, same_val = split_scenes(344, 0.1, seed=0, prefix=344)
    np.testing.assert_array_equal(same_train, old_train)
    np.testing.assert_array_equal(same_val, old_val)
    with pytest.raises(ValueError, match="split prefix"):
        split_scenes(10, 0.1, seed=0, prefix=11)


def test_balanced_bce_weighs_the_classes_equally() -> None:
    logits = torch.tensor([2.0, -1.0, -1.0, -1.0])
    labels = torch.tensor([1.0, 0.0, 0.0, 0.0])
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    want = 0.5 * bce(logits[:1], labels[:1]) + 0.5 * bce(logits[1:], labels[1:])
    assert balanced_bce(logits, labels) == pytest.approx(float(want))
    assert balanced_bce(logits[1:], labels[1:]) == pytest.approx(float(bce(logits[1:], labels[1:])))


def test_average_precision() -> None:
    assert average_precision(np.array([0.9, 0.8, 0.1]), np.array([1, 1, 0])) == pytest.approx(1.0)
    assert average_precision(np.array([0.9, 0.8, 0.1]), np.array([0, 1, 1])) == pytest.approx((1 / 2 + 2 / 3) / 2)


CFG = TrainConfig(preset="tiny", steps=40, lr=3e-3, warmup_steps=2, val_fraction=0.34, val_every=10,
                  log_every=5, checkpoint_minutes=60.0, threads=1, edge_dtype="fp32")


def _train_loss(trainer: Trainer) -> float:
    trainer.model.eval()
    with torch.no_grad():
        return float(np.mean([float(balanced_bce(*(x[0] for x in trainer._forward([e]))))
                              for e in trainer.train_examples]))


def test_a_few_steps_lower_the_loss(tmp_path: Path, bundle: TrainingBundle) -> None:
    trainer = Trainer(bundle, tmp_path, CFG)
    before = _train_loss(trainer)
    card = trainer.fit(progress=False)
    after = _train_loss(trainer)
    assert after < before - 0.1, (before, after)
    assert {"val_loss", "val_accuracy", "val_ap"} <= set(card["validation"])
    assert card["training"]["steps_done"] == 40
    from orbitgrasp.model.cpu import cpu_info

    assert card["training"]["hardware"].endswith(cpu_info().describe())  # the CPU named, not only "cpu"
    for name in ("log.csv", "curves.png", "model.safetensors", "card.json", "checkpoint.pt",
                 "best.safetensors", "best.json"):
        assert (tmp_path / name).stat().st_size > 0
    # best.*: the validation with the highest AP in the log, and its weights
    rows = [r for r in _log(tmp_path) if r["val_ap"]]
    top = max(rows, key=lambda r: float(r["val_ap"]))
    best = json.loads((tmp_path / "best.json").read_text())
    assert best["version"] == f"step-{top['step']}" == f"step-{card['training']['best_step']}"
    assert best["validation"]["val_ap"] == pytest.approx(float(top["val_ap"]))
    assert best["tensor_sha256"] == tensor_checksum(tmp_path / "best.safetensors")
    model, meta = load_weights(tmp_path / "model.safetensors")
    assert meta["version"] == "step-40"
    assert card["tensor_sha256"] == tensor_checksum(tmp_path / "model.safetensors")
    for a, b in zip(model.state_dict().values(), trainer.model.state_dict().values()):
        assert torch.equal(a, b.cpu())


def test_evaluate_scores_weights_on_the_run_s_held_out_grasps(tmp_path: Path, bundle: TrainingBundle, capsys) -> None:
    from orbitgrasp.cli import main as cli_main

    config = replace(CFG, steps=10, val_every=5)
    trainer = Trainer(bundle, tmp_path / "run", config)
    card = trainer.fit(progress=False)
    best = json.loads((tmp_path / "run" / "best.json").read_text())
    bundle.save(tmp_path / "b.npz")
    weights = [tmp_path / "run" / "model.safetensors", tmp_path / "run" / "best.safetensors"]
    argv = ["evaluate", "--data", str(tmp_path / "b.npz"), *map(str, weights), "--val-fraction", "0.34", "--threads", "1", "--json"]
    assert cli_main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    held_out = trainer.val_examples
    assert out["examples"] == len(held_out) and out["grasps"] == sum(len(e.labels) for e in held_out)
    # the same figures the run's own validation gave these weights
    for path, expected in zip(weights, (card["validation"], best["validation"])):
        got = out["results"][str(path)]
        assert set(got) == set(expected)
        for key, value in expected.items():
            assert got[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key
    # --by-kind adds a row per scene kind; "all" is the plain figure
    assert cli_main([*argv, "--by-kind"]) == 0
    by_kind = json.loads(capsys.readouterr().out)
    assert by_kind["examples_by_kind"] == {"all": len(held_out), "synthetic": len(held_out)}
    assert by_kind["results"][str(weights[0])]["all"] == out["results"][str(weights[0])]
    assert by_kind["results"][str(weights[0])]["synthetic"] == out["results"][str(weights[0])]
    # another seed holds out other scenes: other figures
    assert cli_main([*argv, "--seed", "1"]) == 0
    other = json.loads(capsys.readouterr().out)["results"][str(weights[0])]
    assert other["val_positive_rate"] != pytest.approx(card["validation"]["val_positive_rate"])
    assert cli_main(["evaluate", "--data", str(tmp_path / "b.npz"), str(weights[0]), "--val-fraction", "0"]) == 1
    assert "no held-out grasps" in capsys.readouterr().err


def _log(folder: Path) -> list[dict[str, str]]:
    with (folder / "log.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def test_a_resumed_run_reaches_the_same_weights_as_an_unbroken_one(tmp_path: Path, bundle: TrainingBundle) -> None:
    config = replace(CFG, steps=6, val_every=100, log_every=1)
    unbroken = Trainer(bundle, tmp_path / "a", config)
    unbroken.fit(progress=False)
    first = Trainer(bundle, tmp_path / "b", config)
    first.fit(progress=False, max_steps=3)  # stops and checkpoints at step 3
    # A kill after two more logged steps, before the next checkpoint: the folder holds
    # the step-3 checkpoint and log rows up to step 5.
    shutil.copyfile(tmp_path / "b" / "checkpoint.pt", tmp_path / "step3.pt")
    Trainer(bundle, tmp_path / "b", config).fit(progress=False, max_steps=2)
    assert [r["step"] for r in _log(tmp_path / "b")] == ["1", "2", "3", "4", "5"]
    shutil.copyfile(tmp_path / "step3.pt", tmp_path / "b" / "checkpoint.pt")
    resumed = Trainer(bundle, tmp_path / "b", config)
    assert resumed.step == 3
    resumed.fit(progress=False)
    for (k, a), b in zip(unbroken.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), k
    # The log holds every step once, with the unbroken run's losses (dropout is on: the
    # restored RNG state gives the same masks).
    a_log, b_log = _log(tmp_path / "a"), _log(tmp_path / "b")
    assert [r["step"] for r in b_log] == [str(i) for i in range(1, 7)]
    for ra, rb in zip(a_log, b_log):
        assert (ra["step"], ra["loss"], ra["grad_norm"]) == (rb["step"], rb["loss"], rb["grad_norm"])
    # Same tensors, so the same tensor checksum; the cards (wall_s) tell the files apart.
    cards = [json.loads((tmp_path / d / "card.json").read_text()) for d in ("a", "b")]
    assert cards[0]["tensor_sha256"] == cards[1]["tensor_sha256"] == tensor_checksum(tmp_path / "b" / "model.safetensors")
    for card, d in zip(cards, ("a", "b")):
        assert card["sha256"] == sha256_file(tmp_path / d / "model.safetensors")
    with pytest.raises(ValueError, match="different settings"):
        Trainer(bundle, tmp_path / "b", replace(config, lr=1e-3))


def test_a_restart_without_a_checkpoint_drops_the_lost_run_s_log_rows(tmp_path: Path, bundle: TrainingBundle) -> None:
    config = replace(CFG, steps=4, val_every=100, log_every=1)
    Trainer(bundle, tmp_path, config).fit(progress=False, max_steps=2)
    (tmp_path / "checkpoint.pt").unlink()  # killed before its first checkpoint
    Trainer(bundle, tmp_path, config).fit(progress=False)
    assert [r["step"] for r in _log(tmp_path)] == ["1", "2", "3", "4"]


def test_the_checkpoint_loads_with_weights_only_and_holds_the_rng_states(tmp_path: Path, bundle: TrainingBundle) -> None:
    trainer = Trainer(bundle, tmp_path, replace(CFG, steps=2))
    trainer.fit(progress=False)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert torch.equal(state["torch_rng"], torch.get_rng_state())
    assert ("cuda_rng" in state) == (trainer.device.type == "cuda")
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_resumed_cuda_run_restores_the_device_rng(tmp_path: Path, bundle: TrainingBundle) -> None:
    config = replace(CFG, steps=6, val_every=100, device="cuda")
    first = Trainer(bundle, tmp_path, config)
    first.fit(progress=False, max_steps=3)
    at_checkpoint = torch.cuda.get_rng_state()
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert torch.equal(state["cuda_rng"].cpu(), at_checkpoint)
    torch.cuda.manual_seed(12345)  # another process would start from the seed
    resumed = Trainer(bundle, tmp_path, config)  # seeds, then restores
    assert resumed.step == 3 and torch.equal(torch.cuda.get_rng_state(), at_checkpoint)
    # The next dropout masks are the ones the unbroken run draws.
    mask = torch.nn.functional.dropout(torch.ones(4096, device="cuda"), 0.5)
    torch.cuda.set_rng_state(at_checkpoint)
    assert torch.equal(mask, torch.nn.functional.dropout(torch.ones(4096, device="cuda"), 0.5))


def test_bf16_edges_and_recomputation_are_runtime_settings(tmp_path: Path, bundle: TrainingBundle) -> None:
    """The CPU training settings of ``orbitgrasp bench``: bf16 edge matmuls and recomputed
    sampling blocks train (the loss falls), and a run may resume with another recompute mode."""
    from orbitgrasp.model.nn import EquivariantGraphAttention

    config = replace(CFG, edge_dtype="bf16", recompute="sampling")
    trainer = Trainer(bundle, tmp_path, config)
    attention = [m for m in trainer.model.modules() if isinstance(m, EquivariantGraphAttention)]
    assert all(m.edge_dtype == torch.bfloat16 for m in attention)
    assert any(m.checkpoint for m in attention) and not all(m.checkpoint for m in attention)
    before = _train_loss(trainer)
    trainer.fit(progress=False, max_steps=20)
    assert _train_loss(trainer) < before
    resumed = Trainer(bundle, tmp_path, replace(config, recompute="none"))
    assert resumed.step == 20
    with pytest.raises(ValueError, match="edge_dtype"):
        Trainer(bundle, tmp_path / "x", replace(CFG, edge_dtype="fp16"))


def test_auto_edge_precision_follows_the_cpu_flags():
    """bf16 only with hardware bf16 matmuls: AVX2-only CPUs (no amx_bf16 / avx512_bf16) get fp32."""
    from orbitgrasp.model.cpu import fast_bf16, resolve_precision

    avx2_only = {"sse4_2", "avx", "avx2", "fma", "f16c"}
    assert not fast_bf16("cpu", flags=avx2_only)
    assert resolve_precision("auto", "cpu", flags=avx2_only) == "fp32"
    for flag in ("amx_bf16", "avx512_bf16"):
        assert resolve_precision("auto", "cpu", flags=avx2_only | {flag, "avx512f"}) == "bf16"
    assert resolve_precision("bf16", "cpu", flags=avx2_only) == "bf16"  # an explicit choice is kept
    assert resolve_precision("fp32", "cpu", flags={"amx_bf16"}) == "fp32"
    with pytest.raises(ValueError, match="precision"):
        resolve_precision("fp16", "cpu")


def test_cpuinfo_gives_the_model_its_family_and_number_and_the_flags(tmp_path):
    """One model name ("AMD EPYC") covers CPUs of very different speed: the description
    carries the family and model numbers; only the first processor's block is read."""
    from orbitgrasp.model.cpu import CpuInfo, _read_cpuinfo

    x86 = tmp_path / "x86"
    x86.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\n"
                   "model name\t: AMD EPYC\nflags\t\t: fpu avx2 avx512f avx512_bf16\n\n"
                   "processor\t: 1\ncpu family\t: 99\nmodel\t\t: 9\nmodel name\t: other\n")
    info = _read_cpuinfo(str(x86))
    assert info == {"family": "26", "model_number": "2", "model": "AMD EPYC",
                    "flags": "fpu avx2 avx512f avx512_bf16"}
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd bf16\n\n")
    assert _read_cpuinfo(str(arm)) == {"flags": "fp asimd bf16"}
    assert _read_cpuinfo(str(tmp_path / "missing")) == {}
    c = CpuInfo("AMD EPYC", frozenset({"avx512_bf16"}), "AVX512", 2, family="26", model_number="2")
    assert c.describe() == "AMD EPYC (family 26 model 2, 2 cores, AVX512, avx512_bf16)"
    assert CpuInfo("Neoverse", frozenset(), "DEFAULT", 4).describe() == "Neoverse (4 cores, DEFAULT, no bf16 instructions)"


def test_the_trainer_resolves_auto_on_this_machine(bundle, tmp_path):
    from orbitgrasp.model.cpu import resolve_precision

    trainer = Trainer(bundle, tmp_path / "auto", replace(CFG, edge_dtype="auto"))
    expected = resolve_precision("auto", "cpu")
    assert trainer.edge_precision == expected
    attention = [m for m in trainer.model.modules() if hasattr(m, "edge_dtype")]
    want = torch.bfloat16 if expected == "bf16" else None
    assert attention and all(m.edge_dtype == want for m in attention)


def test_fine_tuning_starts_from_the_given_weights_and_the_card_says_so(tmp_path: Path, bundle: TrainingBundle) -> None:
    """``--init``: step 0 holds the given weights (not the seed's initialisation), the run
    trains from there, and the card names the starting file and the labels' gripper."""
    first = Trainer(bundle, tmp_path / "a", CFG)
    first.fit(progress=False, max_steps=10)
    start = first.export()
    init = tmp_path / "a" / "model.safetensors"
    tuned = Trainer(bundle, tmp_path / "b", replace(CFG, init=str(init), seed=1))
    for a, b in zip(first.model.state_dict().values(), tuned.model.state_dict().values()):
        assert torch.equal(a, b)
    card = tuned.fit(progress=False, max_steps=5)
    assert card["init"]["sha256"] == start["sha256"] == sha256_file(init)
    assert card["init"]["tensor_sha256"] == start["tensor_sha256"]
    assert card["gripper"] == card["data"]["gripper"] == "panda"
    assert any(not torch.equal(a, b) for a, b in zip(first.model.state_dict().values(),
                                                     tuned.model.state_dict().values()))
    # a resumed fine-tuning run continues from its checkpoint, not from the file again
    again = Trainer(bundle, tmp_path / "b", replace(CFG, init=str(init), seed=1))
    assert again.step == 5
    for a, b in zip(again.model.state_dict().values(), tuned.model.state_dict().values()):
        assert torch.equal(a, b)
    wider = replace(CFG, preset="cpu-l2m2" if CFG.preset != "cpu-l2m2" else "tiny", init=str(init))
    with pytest.raises(ValueError, match="preset"):
        Trainer(bundle, tmp_path / "c", wider)


def test_a_bundle_knows_its_gripper_and_refuses_a_mix(tmp_path: Path, bundle: TrainingBundle) -> None:
    from orbitgrasp.model.training.trainer import bundle_gripper

    assert bundle_gripper(bundle) == "panda"  # bundles made before prepare recorded it
    robotiq = replace(bundle, scenes=[{**s, "gripper": "robotiq_2f85"} for s in bundle.scenes])
    assert bundle_gripper(robotiq) == "robotiq_2f85"
    assert Trainer(robotiq, tmp_path / "r", CFG).data_info["gripper"] == "robotiq_2f85"
    mixed = replace(bundle, scenes=[{**s, "gripper": g} for s, g in zip(bundle.scenes, ["panda", "robotiq_2f85", "panda"])])
    with pytest.raises(ValueError, match="mixes"):
        bundle_gripper(mixed)


def _no_dropout(trainer: Trainer) -> Trainer:
    from orbitgrasp.model.nn import DropPath, EquivariantDropout, EquivariantGraphAttention

    for m in trainer.model.modules():
        if isinstance(m, (DropPath, EquivariantDropout)):
            m.p = 0.0
        elif isinstance(m, EquivariantGraphAttention):
            m.attention_dropout = 0.0
    return trainer


def test_data_parallel_steps_equal_one_thread_s_up_to_rounding(tmp_path: Path, bundle: TrainingBundle) -> None:
    config = replace(CFG, steps=3, batch_size=2, val_every=100, log_every=1)
    threads = torch.get_num_threads()
    try:
        one = _no_dropout(Trainer(bundle, tmp_path / "one", config))
        two = _no_dropout(Trainer(bundle, tmp_path / "two", replace(config, data_parallel=2)))
        assert torch.get_num_threads() == 1  # each worker on one torch thread
        for _ in range(3):
            a, b = one.train_step(), two.train_step()
            assert a["loss"] == pytest.approx(b["loss"], rel=1e-5) and a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-4)
    finally:
        torch.set_num_threads(threads)
    for (k, x), y in zip(one.model.state_dict().items(), two.model.state_dict().values()):
        torch.testing.assert_close(y, x, atol=1e-6, rtol=1e-5, msg=k)


def test_data_parallel_runs_repeat_and_resume_exactly(tmp_path: Path, bundle: TrainingBundle) -> None:
    """Dropout is on: each worker's masks come from its own (seed, step, worker) generator."""
    config = replace(CFG, steps=4, batch_size=2, data_parallel=2, val_every=100, log_every=1)
    threads = torch.get_num_threads()
    try:
        a = Trainer(bundle, tmp_path / "a", config)
        a.fit(progress=False)
        b = Trainer(bundle, tmp_path / "b", config)
        b.fit(progress=False, max_steps=2)
        b = Trainer(bundle, tmp_path / "b", config)
        assert b.step == 2
        b.fit(progress=False)
    finally:
        torch.set_num_threads(threads)
    for (k, x), y in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        assert torch.equal(x, y), k
    assert [r["loss"] for r in _log(tmp_path / "a")] == [r["loss"] for r in _log(tmp_path / "b")]
    with pytest.raises(ValueError, match="different settings"):  # it changes the run, unlike threads
        Trainer(bundle, tmp_path / "b", replace(config, data_parallel=1))
    with pytest.raises(ValueError, match="divide batch_size"):
        Trainer(bundle, tmp_path / "c", replace(config, batch_size=3))
    with pytest.raises(ValueError, match="recompute"):
        Trainer(bundle, tmp_path / "d", replace(config, recompute="sampling"))


def test_a_checkpoint_from_before_a_setting_existed_resumes_with_its_default(tmp_path: Path, bundle: TrainingBundle) -> None:
    config = replace(CFG, steps=2, val_every=100)
    Trainer(bundle, tmp_path, config).fit(progress=False, max_steps=1)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    saved = json.loads(state["config"])
    del saved["data_parallel"]
    state["config"] = json.dumps(saved)
    torch.save(state, tmp_path / "checkpoint.pt")
    assert Trainer(bundle, tmp_path, config).step == 1


def test_a_run_resumes_only_on_its_own_bundle(tmp_path: Path, bundle: TrainingBundle, caplog) -> None:
    """The checkpoint records the bundle's content fingerprint: the same data in another file
    resumes, other data is refused (its scene split would differ), and a checkpoint from
    before the record resumes with a warning."""
    config = replace(CFG, steps=2, val_every=100)
    Trainer(bundle, tmp_path, config).fit(progress=False, max_steps=1)
    bundle.save(tmp_path / "copy.npz")
    copy = TrainingBundle.load(tmp_path / "copy.npz")
    assert copy.fingerprint() == bundle.fingerprint()
    assert Trainer(copy, tmp_path, config).step == 1
    other = TrainingBundle(**{**bundle.__dict__, "label": 1 - bundle.label})
    assert other.fingerprint() != bundle.fingerprint()
    with pytest.raises(ValueError, match="another bundle"):
        Trainer(other, tmp_path, config)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    del state["data_fingerprint"]
    torch.save(state, tmp_path / "checkpoint.pt")
    with caplog.at_level("WARNING", logger="orbitgrasp.model.training.trainer"):
        assert Trainer(other, tmp_path, config).step == 1
    assert "does not record its bundle" in caplog.text
    Trainer(bundle, tmp_path / "done", config).fit(progress=False)
    card = json.loads((tmp_path / "done" / "card.json").read_text())
    assert card["data"]["fingerprint"] == bundle.fingerprint()


def test_the_train_command_names_its_data_and_whether_it_resumes(tmp_path: Path, bundle: TrainingBundle, capsys) -> None:
    from orbitgrasp.cli import main as cli_main

    bundle.save(tmp_path / "b.npz")
    argv = ["train", "--data", str(tmp_path / "b.npz"), "--out", str(tmp_path / "run"), "--preset", "tiny",
            "--steps", "2", "--val-fraction", "0.34", "--val-every", "100", "--threads", "1", "--no-progress"]
    assert cli_main([*argv, "--max-steps", "1"]) == 0
    err = capsys.readouterr().err
    assert f"fingerprint {bundle.fingerprint()}" in err and "3 scenes (2 train, 1 held out)" in err and "new run" in err
    assert cli_main(argv) == 0
    assert "resuming at step 1" in capsys.readouterr().err


def test_multi_view_scenes_get_the_multi_view_context_window(bundle: TrainingBundle) -> None:
    """The reference's windows by the scene's view: 700-800 context points single view,
    800-900 multi-view; a config given applies to every scene."""
    scenes = [dict(s) for s in bundle.scenes]
    scenes[1]["view"] = "multi"
    mixed = replace(bundle, scenes=scenes)
    sizes = {e.scene: len(e.points) for e in build_examples(mixed, np.arange(mixed.num_scenes))}
    assert 800 <= sizes[1] <= 900
    assert all(700 <= sizes[s] <= 800 for s in (0, 2))
    fixed = build_examples(mixed, np.arange(mixed.num_scenes), config=NeighbourhoodConfig())
    assert all(700 <= len(e.points) <= 800 for e in fixed)

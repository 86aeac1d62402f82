"""The whole network: equivariance, invariances, batching, determinism, gradients, config."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from orbitgrasp.model.benchmarks.network import main as bench_main
from orbitgrasp.model.benchmarks.network import synthetic_neighbourhoods
from orbitgrasp.model.config import (
    DEFAULT_PRESET,
    PRESETS,
    NetworkConfig,
    config_from_dict,
    config_to_dict,
    get_preset,
)
from orbitgrasp.model.network import GraspQualityNet
from orbitgrasp.model.orbit import orbit_directions, orbit_logits
from orbitgrasp.model.testing import INVARIANT, POINTS, VECTORS, assert_equivariant, sh_rep

#: A small but complete configuration: three levels, every block kind, L = 3.
SMALL = get_preset("tiny").replace(lmax=3, mmax=2)


def _net(config: NetworkConfig, dtype=torch.float64, seed: int = 0) -> GraspQualityNet:
    torch.manual_seed(seed)
    return GraspQualityNet(config).to(dtype).eval()


def _inputs(k: int = 1, points: int = 120, seed: int = 0):
    return synthetic_neighbourhoods(k, points, seed=seed, dtype=torch.float64)


# --------------------------------------------------------------------------- config
def test_paper_presets_parameter_counts():
    counts = {
        name: GraspQualityNet(PRESETS[name]).num_parameters() for name in ("l1m1", "l2m2", "l3m2")
    }
    assert 3.5e6 < counts["l1m1"] < 4.5e6
    assert 6.5e6 < counts["l2m2"] < 9e6
    assert 12e6 < counts["l3m2"] < 15e6
    assert PRESETS["l3m2"].sphere_channels == 64 and PRESETS["l3m2"].num_attention_blocks == 15
    # the reference code's topology: 16 attention calls
    assert PRESETS["l3m2-ref"].num_attention_blocks == 16 and PRESETS["l3m2-ref"].skip_merge == "scaled_sum"


def test_config_round_trip_and_unknown_keys():
    for cfg in PRESETS.values():
        d = json.loads(json.dumps(config_to_dict(cfg)))
        assert config_from_dict(d) == cfg
    with pytest.raises(ValueError, match=r"unknown NetworkConfig keys.*bogus"):
        config_from_dict({"lmax": 2, "bogus": 1})
    with pytest.raises(KeyError, match="unknown preset"):
        get_preset("l9m9")
    assert DEFAULT_PRESET in PRESETS
    with pytest.raises(dataclasses.FrozenInstanceError):
        PRESETS["l3m2"].lmax = 2  # type: ignore[misc]


@pytest.mark.parametrize(
    "changes",
    [
        {"mmax": 4},
        {"radii": (0.01, 0.02)},
        {"fps_ratios": (0.5, 0.3, 0.3)},
        {"activation": "relu"},
        {"blocks_down": (1, 0, 1)},
        {"attention_dropout": 1.0},
        {"skip_merge": "concat"},
        {"skip_merge": "scaled_sum"},  # needs blocks_up (2, 3, 3) for blocks_down (2, 3, 2)
    ],
)
def test_config_validation(changes):
    with pytest.raises(ValueError):
        NetworkConfig(**{**config_to_dict(NetworkConfig()), **changes})


# --------------------------------------------------------------------------- equivariance
def _model_fn(net):
    return lambda p, n: net(p, n)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_network_is_equivariant(dtype):
    # float32 without the 1 m test translation: float32 holds coordinates near 1 m only to
    # ~6e-8 m, which can flip FPS/neighbour choices (a discontinuity of any kNN/FPS graph);
    # the network's inputs are mean-centred neighbourhoods. float64 is checked translated.
    net = _net(SMALL, dtype)
    p, n, _ = _inputs()
    assert_equivariant(
        _model_fn(net),
        [(p, POINTS), (n, VECTORS)],
        sh_rep(SMALL.lmax),
        dtype=dtype,
        translate=dtype == torch.float64,
    )


@pytest.mark.parametrize(
    "name",
    [
        pytest.param("l1m1", marks=pytest.mark.slow),
        pytest.param("l2m2", marks=pytest.mark.slow),
        pytest.param("l3m2", marks=pytest.mark.slow),
        pytest.param("l3m2-ref", marks=pytest.mark.slow),
        "cpu-l2m2",
        "cpu-l3m2",
        "cpu-l2m2-ref",
    ],
)
def test_presets_are_equivariant_on_tiny_inputs(name):
    cfg = PRESETS[name]
    net = _net(cfg)
    p, n, _ = _inputs(points=30)
    assert_equivariant(_model_fn(net), [(p, POINTS), (n, VECTORS)], sh_rep(cfg.lmax), trials=1)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_scaled_sum_skips_are_equivariant_and_change_the_network(dtype):
    """The reference topology on SMALL's levels: (1, 1, 1) down, (1, 1, 1) up; and with two
    blocks per level, (2, 2, 2) down and (2, 2, 3) up, every skip merged."""
    for down, up in (((1, 1, 1), (1, 1, 1)), ((2, 2, 2), (2, 2, 3))):
        cfg = SMALL.replace(blocks_down=down, blocks_up=up, skip_merge="scaled_sum")
        net = _net(cfg, dtype)
        p, n, _ = _inputs()
        assert_equivariant(_model_fn(net), [(p, POINTS), (n, VECTORS)], sh_rep(cfg.lmax), dtype=dtype,
                           translate=dtype == torch.float64)
    # the same weights with the other merge give other outputs
    plain = _net(SMALL.replace(blocks_down=(1, 1, 1), blocks_up=(1, 1, 1)), torch.float64)
    merged = _net(SMALL.replace(blocks_down=(1, 1, 1), blocks_up=(1, 1, 1), skip_merge="scaled_sum"), torch.float64)
    merged.load_state_dict(plain.state_dict())
    p, n, _ = _inputs()
    assert not torch.allclose(plain(p, n), merged(p, n))


def test_orbit_qualities_are_invariant():
    """Qualities on the rotated orbit equal those on the original orbit."""
    net = _net(SMALL)
    p, n, _ = _inputs()
    a = orbit_directions(n, 36)

    def qualities(p, n, a):
        return orbit_logits(net(p, n), a)

    assert_equivariant(qualities, [(p, POINTS), (n, VECTORS), (a, VECTORS)], INVARIANT)


def test_silu_variant_error_is_small_but_not_exact():
    net = _net(SMALL.replace(activation="silu"))
    p, n, _ = _inputs()
    err = assert_equivariant(
        _model_fn(net), [(p, POINTS), (n, VECTORS)], sh_rep(SMALL.lmax), tolerance=1e-2
    )
    assert err > 1e-10  # aliasing of SiLU on a finite grid


def test_the_comparison_presets_differ_from_the_default_in_one_field():
    base = dataclasses.asdict(PRESETS["cpu-l2m2"])
    for name, changed in (("cpu-l2m2-silu", {"activation": "silu"}), ("cpu-l2m2-ref", {"skip_merge": "scaled_sum"})):
        other = dataclasses.asdict(PRESETS[name])
        assert {k: v for k, v in other.items() if base[k] != v} == changed
    net = _net(PRESETS["cpu-l2m2-silu"])
    p, n, _ = _inputs(points=30)
    assert_equivariant(_model_fn(net), [(p, POINTS), (n, VECTORS)], sh_rep(2), trials=1, tolerance=1e-2)


def test_bf16_edges_error_is_bounded():
    net = _net(SMALL, torch.float32).set_edge_dtype(torch.bfloat16)
    p, n, _ = _inputs()
    err = assert_equivariant(
        _model_fn(net),
        [(p, POINTS), (n, VECTORS)],
        sh_rep(SMALL.lmax),
        dtype=torch.float32,
        tolerance=5e-2,
        translate=False,
    )
    ref = _net(SMALL, torch.float32)(p.float(), n.float())
    got = net(p.float(), n.float())
    assert err < 5e-2 and ((got - ref).abs().max() / ref.abs().max()).item() < 5e-2


@pytest.mark.parametrize("grid_mlp, setting, lowered", [
    (True, None, True), (False, None, False), (True, False, False), (False, True, True),
])
def test_bf16_lowers_the_ffn_grid_where_it_is_a_grid_mlp(grid_mlp, setting, lowered):
    """``set_edge_dtype(bf16)`` lowers the FFN grid of grid-MLP presets (faster there on CPU),
    not the single grid of the others, unless ``ffn_grid_low_precision`` says otherwise."""
    from orbitgrasp.model.nn import GridFeedForward

    net = GraspQualityNet(SMALL.replace(ffn_grid_mlp=grid_mlp))
    net.ffn_grid_low_precision = setting
    net.set_edge_dtype(torch.bfloat16)
    ffns = [m for m in net.modules() if isinstance(m, GridFeedForward)]
    assert ffns and all(m.grid_dtype == (torch.bfloat16 if lowered else None) for m in ffns)
    net.set_edge_dtype(None)
    assert all(m.grid_dtype is None for m in ffns)


# --------------------------------------------------------------------------- invariances, batching
def test_translation_invariance_and_centring():
    net = _net(SMALL)
    p, n, _ = _inputs()
    out = net(p, n)
    torch.testing.assert_close(
        net(p + torch.tensor([0.3, -2.0, 5.0], dtype=p.dtype), n), out, atol=1e-9, rtol=0
    )


def test_permutation_equivariance():
    net = _net(SMALL)
    p, n, _ = _inputs()
    perm = torch.randperm(p.shape[0], generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(net(p[perm], n[perm]), net(p, n)[perm], atol=1e-9, rtol=1e-7)


def test_ragged_batch_equals_separate_passes():
    net = _net(SMALL)
    p, n, b = _inputs(k=3, points=100)
    out = net(p, n, b)
    # ragged: drop 30 points of the middle neighbourhood
    keep = torch.ones(p.shape[0], dtype=torch.bool)
    keep[100:130] = False
    out_r = net(p[keep], n[keep], b[keep])
    for s in range(3):
        m = b == s
        torch.testing.assert_close(out[m], net(p[m], n[m]), atol=1e-9, rtol=1e-7)
        mr = b[keep] == s
        torch.testing.assert_close(
            out_r[mr], net(p[keep][b[keep] == s], n[keep][b[keep] == s]), atol=1e-9, rtol=1e-7
        )


def test_chunk_size_does_not_change_the_result():
    net = _net(SMALL)
    p, n, _ = _inputs()
    out = net(p, n)
    net.edge_chunk_size = 37
    torch.testing.assert_close(net(p, n), out, atol=1e-10, rtol=0)


def test_no_grad_path_matches_autograd_path():
    net = _net(SMALL)
    p, n, _ = _inputs()
    out = net(p, n)
    with torch.no_grad():
        torch.testing.assert_close(net(p, n), out, atol=1e-12, rtol=0)


def test_determinism_for_a_fixed_seed():
    p, n, _ = _inputs()
    a, b = _net(SMALL, seed=5), _net(SMALL, seed=5)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    assert torch.equal(a(p, n), b(p, n))
    assert not torch.equal(a(p, n), _net(SMALL, seed=6)(p, n))


def test_gradients_reach_every_parameter():
    net = _net(SMALL.replace(attention_dropout=0.0, projection_dropout=0.0, drop_path=0.0)).train()
    p, n, b = _inputs(k=2, points=100)
    out = net(p, n, b)
    (out * torch.randn_like(out)).sum().backward()
    for name, param in net.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().max() > 0, name


def test_output_shape_and_flops():
    net = _net(get_preset("tiny"), torch.float32)
    p, n, b = synthetic_neighbourhoods(2, 80)
    out = net(p, n, b)
    assert out.shape == (160, 9)
    g = net.build_graph(p, b, 2)
    assert net.flops(g) > 0 and g.edge_counts(net.config)["total"] > 0


def test_bench_list_and_small_run(capsys):
    assert bench_main(["--list", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert {r["preset"] for r in rows} == set(PRESETS)
    assert (
        bench_main(["--preset", "tiny", "--k", "2", "--points", "100", "--repeat", "1", "--json"])
        == 0
    )
    rec = json.loads(capsys.readouterr().out.splitlines()[-1])
    for key in (
        "preset",
        "params",
        "flops_forward",
        "forward_s",
        "forward_backward_s",
        "peak_mem_mb",
        "k",
        "points",
    ):
        assert key in rec
    assert rec["k"] == 2 and rec["points"] == 100 and rec["forward_backward_s"] > 0
    # the dtype follows the CPU (auto), and the roofline is measured in the same run
    from orbitgrasp.model.cpu import cpu_info, resolve_precision

    assert rec["dtype"] == resolve_precision("auto", "cpu") and rec["cpu"] == cpu_info().describe()
    roof = rec["roofline_gflops_per_s"]
    assert roof["fp32"] > 0
    if rec["dtype"] == "bf16":
        assert roof["bf16"] > 0
    assert 0 < rec["roofline_frac"] == pytest.approx(rec["gflops_per_s"] / (roof[rec["dtype"]] or roof["fp32"]))


def test_bench_forward_workers_time_the_grouped_forward(capsys):
    threads = torch.get_num_threads()
    try:
        args = ["--preset", "tiny", "--k", "2", "--points", "100", "--repeat", "1", "--json", "--dtype", "fp32"]
        assert bench_main([*args, "--forward-workers", "2"]) == 0
    finally:
        torch.set_num_threads(threads)
    rec = json.loads(capsys.readouterr().out.splitlines()[-1])
    # the groups each run on one torch thread, and no training step is timed in this mode
    assert rec["forward_workers"] == 2 and rec["threads"] == 1 and rec["forward_backward_s"] is None
    assert rec["forward_s"] > 0 and rec["roofline_gflops_per_s"]["fp32"] > 0
    assert bench_main(["--forward-workers", "0"]) == 2


def test_checkpointing_gives_the_same_gradients():
    cfg = SMALL.replace(attention_dropout=0.0, projection_dropout=0.0, drop_path=0.0)
    p, n, _ = _inputs()
    grads = []
    for ckpt in (False, True):
        net = _net(cfg).train().set_checkpointing(ckpt)
        net(p, n).square().sum().backward()
        grads.append({k: v.grad.clone() for k, v in net.named_parameters()})
    for k in grads[0]:
        torch.testing.assert_close(grads[1][k], grads[0][k], atol=1e-10, rtol=1e-8)


# --------------------------------------------------------------------------- needed rows
def _needed(p: torch.Tensor, fraction: float = 0.25, seed: int = 3) -> torch.Tensor:
    return torch.rand(p.shape[0], generator=torch.Generator().manual_seed(seed)) < fraction


@pytest.mark.parametrize(
    "config",
    [
        SMALL,  # one block per level: the finest level's up-sampling block, then the output
        SMALL.replace(blocks_up=(3, 2, 1)),  # within-level blocks after it: the sets grow per hop
        SMALL.replace(blocks_down=(2, 2, 1), blocks_up=(2, 2, 1), skip_merge="scaled_sum"),
        SMALL.replace(fps_ratios=(1.0,), radii=(0.015,), max_neighbors=(8,), blocks_down=(1,), blocks_up=(1,)),
    ],
    ids=["one-block", "within-blocks", "scaled-sum", "one-level"],
)
def test_needed_rows_equal_the_full_pass_and_the_rest_are_nan(config):
    net = _net(config)
    p, n, b = _inputs(k=3, points=100)
    needed = _needed(p)
    full = net(p, n, b)
    part = net(p, n, b, needed=needed)
    assert part.shape == full.shape
    assert part[~needed].isnan().all() and not part[needed].isnan().any()
    torch.testing.assert_close(part[needed], full[needed], atol=1e-12, rtol=1e-10)
    every = net(p, n, b, needed=torch.ones_like(needed))
    torch.testing.assert_close(every, full, atol=1e-12, rtol=1e-10)
    none = net(p, n, b, needed=torch.zeros_like(needed))
    assert none.shape == full.shape and none.isnan().all()


@pytest.mark.parametrize("recompute", ["none", "all"])
def test_needed_rows_give_the_same_gradients(recompute):
    cfg = SMALL.replace(attention_dropout=0.0, projection_dropout=0.0, drop_path=0.0, blocks_up=(2, 1, 1))
    p, n, b = _inputs(k=2, points=100)
    needed = _needed(p, 0.1)
    weights = torch.randn(p.shape[0], (cfg.lmax + 1) ** 2, dtype=p.dtype, generator=torch.Generator().manual_seed(4))
    grads = []
    for mask in (None, needed):
        net = _net(cfg).train().set_checkpointing(recompute)
        out = net(p, n, b) if mask is None else net(p, n, b, needed=mask)
        (out[needed] * weights[needed]).sum().backward()
        grads.append({k: v.grad.clone() for k, v in net.named_parameters() if v.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for k in grads[0]:
        torch.testing.assert_close(grads[1][k], grads[0][k], atol=1e-10, rtol=1e-8)


def test_needed_rows_are_equivariant():
    net = _net(SMALL)
    p, n, b = _inputs(k=2, points=100)
    needed = _needed(p)
    assert_equivariant(
        lambda pp, nn_: net(pp, nn_, b, needed=needed)[needed],
        [(p, POINTS), (n, VECTORS)],
        sh_rep(SMALL.lmax),
    )


def test_needed_must_be_a_bool_row_mask():
    net = _net(SMALL)
    p, n, b = _inputs(k=1, points=60)
    with pytest.raises(ValueError, match="needed must be"):
        net(p, n, b, needed=torch.ones(p.shape[0] - 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="needed must be"):
        net(p, n, b, needed=torch.ones(p.shape[0], dtype=torch.long))


def test_bench_rows_inner_times_the_detectors_rows_and_counts_less_work(capsys):
    args = ["--preset", "tiny", "--k", "2", "--repeat", "1", "--json", "--no-backward", "--dtype", "fp32"]
    recs = {}
    for rows in ("inner", "all"):
        assert bench_main([*args, "--rows", rows]) == 0
        recs[rows] = json.loads(capsys.readouterr().out.splitlines()[-1])
    inner, full = recs["inner"], recs["all"]
    assert inner["rows"] == "inner" and full["rows"] == "all" and full["needed_fraction"] == 1.0
    assert 0 < inner["needed_fraction"] < 1  # 800-point neighbourhoods reach past the inner radius
    assert inner["edges"] < full["edges"] and inner["flops_forward"] < full["flops_forward"]

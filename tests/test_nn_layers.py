"""Every layer of orbitgrasp.model.nn passes assert_equivariant (float64 and float32)."""

from __future__ import annotations

import pytest
import torch

from orbitgrasp.model.cloud import radius_neighbors
from orbitgrasp.model.nn import (
    DropPath,
    EdgeLayout,
    EquivariantDropout,
    EquivariantGraphAttention,
    EquivariantRMSNorm,
    GaussianBasis,
    GridFeedForward,
    PointEmbedding,
    RadialMLP,
    S2Grid,
    SeparableS2Activation,
    SO2Convolution,
    SO3Linear,
    TransformerBlock,
    build_edge_set,
    drop_degenerate,
    edge_wigner,
    edges_into,
)
from orbitgrasp.model.so3 import sh_dim, spherical_harmonics
from orbitgrasp.model.testing import INVARIANT, POINTS, VECTORS, assert_equivariant, sh_rep

DTYPES = [torch.float64, torch.float32]
DEGREES = [(1, 1), (2, 1), (2, 2), (3, 2), (3, 3)]


def _features(n: int, lmax: int, c: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, sh_dim(lmax), c, generator=g, dtype=torch.float64)


def _cloud(n: int, seed: int = 0, scale: float = 0.03) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=g, dtype=torch.float64) * scale
    nrm = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return p, nrm / nrm.norm(dim=-1, keepdim=True)


def _edges(
    points: torch.Tensor, layout: EdgeLayout, radius: float = 0.04, k: int = 10, chunk: int = 64
):
    src, dst = radius_neighbors(points, points, radius, k, loop=False)
    src, dst = drop_degenerate(src, dst, points, points, radius)
    return build_edge_set(src, dst, points, points, radius, layout, chunk)


# --------------------------------------------------------------------------- layout, grid
@pytest.mark.parametrize("lmax,mmax", DEGREES)
def test_edge_layout_counts(lmax, mmax):
    lay = EdgeLayout(lmax, mmax)
    assert lay.num_kept == sum(min(2 * l + 1, 2 * mmax + 1) for l in range(lmax + 1))
    assert len(set(lay.kept_index)) == lay.num_kept
    assert all(abs(m) <= mmax for m in lay.kept_m)
    assert lay.block_offsets[-1] == lay.num_kept


@pytest.mark.parametrize("lmax,mmax", DEGREES)
def test_edge_wigner_aligns_edges(lmax, mmax):
    """Rotating Y(v) into the edge frame gives Y(e_z): only m = 0 entries remain."""
    lay = EdgeLayout(lmax, mmax)
    v = torch.randn(50, 3, dtype=torch.float64)
    d = edge_wigner(v, lay)
    y = d @ spherical_harmonics(v, lmax)[..., None]
    want = spherical_harmonics(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), lmax)[
        0, list(lay.kept_index)
    ]
    torch.testing.assert_close(y[..., 0], want.expand_as(y[..., 0]), atol=1e-12, rtol=0)


@pytest.mark.parametrize("lmax", [1, 2, 3])
@pytest.mark.parametrize("order", [2, 4])
def test_grid_round_trip_is_exact(lmax, order):
    grid = S2Grid(lmax, lmax, order, edge=False)
    to_g, from_g = grid.matrices(torch.float64)
    x = torch.randn(sh_dim(lmax), 5, dtype=torch.float64)
    torch.testing.assert_close(from_g @ (to_g @ x), x, atol=1e-12, rtol=0)


def test_grid_projects_squares_exactly():
    """The order-2 grid gives the same projection of f^2 as a much finer grid."""
    fine = S2Grid(3, 3, 12, edge=False).matrices(torch.float64)
    exact = S2Grid(3, 3, 2, edge=False).matrices(torch.float64)
    x = torch.randn(16, 4, dtype=torch.float64)
    proj = [f @ (t @ x) ** 2 for t, f in (fine, exact)]
    torch.testing.assert_close(proj[1], proj[0], atol=1e-12, rtol=0)


# --------------------------------------------------------------------------- node layers
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("lmax", [1, 2, 3])
def test_so3_linear(dtype, lmax):
    layer = SO3Linear(lmax, 6, 5).to(dtype)
    assert_equivariant(
        layer, [(_features(7, lmax, 6), sh_rep(lmax, -2))], sh_rep(lmax, -2), dtype=dtype
    )


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("lmax", [1, 2, 3])
def test_rms_norm(dtype, lmax):
    layer = EquivariantRMSNorm(lmax, 6).to(dtype)
    with torch.no_grad():
        layer.weight.uniform_(0.5, 1.5)
        layer.bias.normal_()
    assert_equivariant(
        layer, [(_features(7, lmax, 6), sh_rep(lmax, -2))], sh_rep(lmax, -2), dtype=dtype
    )


def test_rms_norm_normalises():
    layer = EquivariantRMSNorm(2, 8, centering=False).double()
    x = _features(4, 2, 8) * 37.0
    y = layer(x)
    bal = 1.0 / ((2 * torch.tensor([0, 1, 1, 1, 2, 2, 2, 2, 2.0]) + 1) * 3)
    rms2 = torch.einsum("nkc,k->nc", y * y, bal.double()).mean(-1)
    torch.testing.assert_close(rms2, torch.ones(4, dtype=torch.float64), atol=1e-6, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("lmax", [1, 2, 3])
def test_node_separable_activation(dtype, lmax):
    layer = SeparableS2Activation(
        lmax, lmax, 5, activation="quadratic", grid_order=2, edge=False
    ).to(dtype)
    x, s = _features(6, lmax, 5), torch.randn(6, 5, dtype=torch.float64)
    assert_equivariant(
        layer, [(x, sh_rep(lmax, -2)), (s, INVARIANT)], sh_rep(lmax, -2), dtype=dtype
    )


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("lmax", [1, 2, 3])
def test_grid_feed_forward(dtype, lmax):
    layer = GridFeedForward(lmax, 6, 12, activation="quadratic", grid_order=4).to(dtype)
    assert_equivariant(
        layer, [(_features(5, lmax, 6), sh_rep(lmax, -2))], sh_rep(lmax, -2), dtype=dtype
    )


def test_grid_feed_forward_silu_error_is_aliasing_only():
    """SiLU on the grid is not band-limited: approximately equivariant, better on finer grids."""
    x = _features(5, 3, 6) * 2.0
    errs = []
    for order in (4, 12):
        torch.manual_seed(0)
        layer = GridFeedForward(3, 6, 12, activation="silu", grid_order=order).double()
        errs.append(assert_equivariant(layer, [(x, sh_rep(3, -2))], sh_rep(3, -2), tolerance=0.5))
    assert errs[1] < errs[0] < 0.5


def test_embedding():
    for dtype in DTYPES:
        layer = PointEmbedding(3, 8, position_scale=0.05).to(dtype)
        p, n = _cloud(9)
        assert_equivariant(layer, [(p, VECTORS), (n, VECTORS)], sh_rep(3, -2), dtype=dtype)


def test_radial_is_invariant():
    basis, mlp = GaussianBasis(16), RadialMLP(16, 8, 12).double()
    v = torch.randn(20, 3, dtype=torch.float64) * 0.02
    assert_equivariant(lambda v: mlp(basis(v.norm(dim=-1) / 0.04)), [(v, VECTORS)], INVARIANT)


def test_dropout_layers_are_equivariant_and_identity_in_eval():
    x = _features(6, 2, 4)
    drop, path = EquivariantDropout(0.5), DropPath(0.5)
    batch = torch.tensor([0, 0, 0, 1, 1, 1])

    def fn(x):
        torch.manual_seed(3)
        return path(drop(x), batch, 2)

    drop.train(), path.train()
    assert_equivariant(fn, [(x, sh_rep(2, -2))], sh_rep(2, -2))
    drop.eval(), path.eval()
    assert torch.equal(fn(x), x)


# --------------------------------------------------------------------------- edge layers
def _global_so2(conv: SO2Convolution, lay: EdgeLayout, extra_ok: bool = True):
    """SO(2) conv wrapped by the edge rotation: a global-frame function of (features, edge vectors)."""

    def fn(x, v):
        d = edge_wigner(v, lay)
        y, extra = conv(torch.bmm(d, x))
        return torch.bmm(d.transpose(1, 2), y), extra

    return fn


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("lmax,mmax", DEGREES)
def test_so2_convolution(dtype, lmax, mmax):
    lay = EdgeLayout(lmax, mmax)
    conv = SO2Convolution(lmax, mmax, 6, 4, extra_m0_channels=3).to(dtype)
    with torch.no_grad():
        conv.bias_m0.normal_()
    x, v = _features(9, lmax, 6), torch.randn(9, 3, dtype=torch.float64)
    assert_equivariant(
        _global_so2(conv, lay),
        [(x, sh_rep(lmax, -2)), (v, VECTORS)],
        [sh_rep(lmax, -2), INVARIANT],
        dtype=dtype,
    )


def test_so2_convolution_matches_complex_form():
    """The fused real 2x2 block form equals the complex product W (x_+ + i x_-)."""
    conv = SO2Convolution(2, 2, 3, 2).double()
    lay = conv.layout
    x = torch.randn(4, lay.num_kept, 3, dtype=torch.float64)
    y, _ = conv(x)
    for i, (wr, wi) in enumerate(zip(conv.weight_real, conv.weight_imag), start=1):
        a, b = lay.block_offsets[i], lay.block_offsets[i + 1]
        h = (b - a) // 2
        z = torch.complex(x[:, a : a + h].reshape(4, -1), x[:, a + h : b].reshape(4, -1))
        w = torch.complex(wr, wi)
        out = (z @ w).reshape(4, h, 2)
        torch.testing.assert_close(y[:, a : a + h], out.real)
        torch.testing.assert_close(y[:, a + h : b], out.imag)


@pytest.mark.parametrize("lmax,mmax", DEGREES)
def test_edge_separable_activation(lmax, mmax):
    lay = EdgeLayout(lmax, mmax)
    act = SeparableS2Activation(
        lmax, mmax, 5, activation="quadratic", grid_order=2, edge=True
    ).double()

    def fn(x, v, s):
        d = edge_wigner(v, lay)
        return torch.bmm(d.transpose(1, 2), act(torch.bmm(d, x), s))

    x, v, s = (
        _features(8, lmax, 5),
        torch.randn(8, 3, dtype=torch.float64),
        torch.randn(8, 5, dtype=torch.float64),
    )
    assert_equivariant(fn, [(x, sh_rep(lmax, -2)), (v, VECTORS), (s, INVARIANT)], sh_rep(lmax, -2))


def _attention(lmax, mmax, c=6, out=5):
    return EquivariantGraphAttention(
        lmax,
        mmax,
        c,
        out,
        hidden_channels=6,
        num_heads=2,
        alpha_channels=4,
        value_channels=3,
        edge_channels=8,
        num_radial_basis=16,
        activation="quadratic",
        grid_order=2,
    )


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("lmax,mmax", DEGREES)
def test_attention(dtype, lmax, mmax):
    torch.manual_seed(0)
    att = _attention(lmax, mmax).to(dtype)
    lay = att.layout
    p, _ = _cloud(40)
    x = _features(40, lmax, 6)
    assert_equivariant(
        lambda p, x: att(x, x, _edges(p, lay)),
        [(p, POINTS), (x, sh_rep(lmax, -2))],
        sh_rep(lmax, -2),
        dtype=dtype,
    )


def test_attention_bipartite_and_chunking():
    """Different source and target sets; the result does not depend on the chunk size."""
    torch.manual_seed(0)
    att = _attention(3, 2).double()
    lay = att.layout
    ps, _ = _cloud(50, seed=1)
    pd = ps[::3]
    xs, xd = _features(50, 3, 6, seed=2), _features(pd.shape[0], 3, 6, seed=3)

    def fn(ps, xs, xd, chunk=16):
        pd = ps[::3]
        src, dst = radius_neighbors(pd, ps, 0.05, 12, loop=True)
        src, dst = drop_degenerate(src, dst, ps, pd, 0.05)
        return att(xs, xd, build_edge_set(src, dst, ps, pd, 0.05, lay, chunk))

    assert_equivariant(fn, [(ps, POINTS), (xs, sh_rep(3, -2)), (xd, sh_rep(3, -2))], sh_rep(3, -2))
    torch.testing.assert_close(fn(ps, xs, xd, 7), fn(ps, xs, xd, 10_000), atol=1e-12, rtol=0)


def test_attention_bf16_error_is_bounded():
    torch.manual_seed(0)
    att = _attention(3, 2).float()
    att.edge_dtype = torch.bfloat16
    p, _ = _cloud(40)
    x = _features(40, 3, 6)
    err = assert_equivariant(
        lambda p, x: att(x, x, _edges(p, att.layout)),
        [(p, POINTS), (x, sh_rep(3, -2))],
        sh_rep(3, -2),
        dtype=torch.float32,
        tolerance=5e-2,
    )
    assert err < 5e-2


@pytest.mark.parametrize("dtype", DTYPES)
def test_transformer_block(dtype):
    torch.manual_seed(0)
    blk = (
        TransformerBlock(
            3,
            2,
            6,
            ffn_hidden_channels=12,
            activation="quadratic",
            ffn_grid_order=4,
            drop_path=0.0,
            norm_eps=1e-5,
            hidden_channels=6,
            num_heads=2,
            alpha_channels=4,
            value_channels=3,
            edge_channels=8,
            num_radial_basis=16,
            grid_order=2,
        )
        .to(dtype)
        .eval()
    )
    p, _ = _cloud(30)
    x = _features(30, 3, 6)
    b = torch.zeros(30, dtype=torch.long)
    assert_equivariant(
        lambda p, x: blk(x, x, _edges(p, blk.attention.layout), b, 1),
        [(p, POINTS), (x, sh_rep(3, -2))],
        sh_rep(3, -2),
        dtype=dtype,
    )


def test_reprs_state_degrees_and_channels():
    mods = [
        SO3Linear(2, 3, 4),
        EquivariantRMSNorm(2, 3),
        SO2Convolution(3, 2, 4, 5),
        SeparableS2Activation(3, 2, 4, activation="quadratic", grid_order=2, edge=True),
        GridFeedForward(2, 3, 6, activation="quadratic", grid_order=4),
        _attention(3, 2),
    ]
    for m in mods:
        r = m.extra_repr()
        assert "lmax=" in r and "channels" in r, r
    assert "mmax=2" in SO2Convolution(3, 2, 4, 5).extra_repr()


@pytest.mark.parametrize("dtype", DTYPES)
def test_feed_forward_without_grid_mlp(dtype):
    layer = GridFeedForward(3, 6, 12, activation="quadratic", grid_order=2, grid_mlp=False).to(
        dtype
    )
    assert layer.grid_weight is None
    assert_equivariant(layer, [(_features(5, 3, 6), sh_rep(3, -2))], sh_rep(3, -2), dtype=dtype)


@pytest.mark.parametrize("block_rows", [None, 4])
@pytest.mark.parametrize("kind", ["quadratic", "silu"])
def test_grid_projection_recomputes_the_grid_with_exact_gradients(kind: str, block_rows) -> None:
    """The memory-saving grid activation: same values as the plain chain, gradients that
    pass gradcheck (float64), and nothing of grid size saved for the backward pass; the
    same in blocks of rows (6 rows in blocks of 4: one full block and a partial one)."""
    from orbitgrasp.model.nn._activation import grid_projection, prescaled_activation

    torch.manual_seed(0)
    to_g = torch.randn(35, 14, dtype=torch.float64)
    from_g = torch.randn(14, 35, dtype=torch.float64)
    h = torch.randn(6, 14, 5, dtype=torch.float64, requires_grad=True)
    plain = from_g @ prescaled_activation(to_g @ h, kind)
    opts = {"block_rows": block_rows}
    torch.testing.assert_close(grid_projection(h, to_g, from_g, kind, **opts), plain)
    with torch.no_grad():
        torch.testing.assert_close(grid_projection(h, to_g, from_g, kind, **opts), plain)
    assert torch.autograd.gradcheck(lambda x: grid_projection(x, to_g, from_g, kind, **opts), (h,))
    saved: list[torch.Size] = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.shape) or t, lambda t: t):
        grid_projection(h, to_g, from_g, kind, **opts).sum().backward()
    assert torch.Size([6, 35, 5]) not in saved and torch.Size([6, 14, 5]) in saved


@pytest.mark.parametrize("block_rows", [None, 3])
@pytest.mark.parametrize("kind", ["quadratic", "silu"])
def test_grid_mlp_recomputes_both_grids_with_exact_gradients(kind: str, block_rows) -> None:
    from orbitgrasp.model.nn._activation import grid_mlp, prescaled_activation

    torch.manual_seed(1)
    to_g = torch.randn(20, 9, dtype=torch.float64)
    from_g = torch.randn(9, 20, dtype=torch.float64)
    y = torch.randn(4, 9, 6, dtype=torch.float64, requires_grad=True)
    w = torch.randn(6, 6, dtype=torch.float64, requires_grad=True)
    plain = from_g @ prescaled_activation(prescaled_activation(to_g @ y, kind) @ w, kind)
    opts = {"block_rows": block_rows}
    torch.testing.assert_close(grid_mlp(y, to_g, from_g, w, kind, **opts), plain)
    with torch.no_grad():
        torch.testing.assert_close(grid_mlp(y, to_g, from_g, w, kind, **opts), plain)
    assert torch.autograd.gradcheck(lambda a, b: grid_mlp(a, to_g, from_g, b, kind, **opts), (y, w))
    saved: list[torch.Size] = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.shape) or t, lambda t: t):
        grid_mlp(y, to_g, from_g, w, kind, **opts).sum().backward()
    assert torch.Size([4, 20, 6]) not in saved


@pytest.mark.parametrize("same", [True, False])
def test_edge_messages_and_aggregate_have_exact_gradients(same: bool) -> None:
    """The attention's two edge ends (gather and rotate into the edge frames; rotate back and
    sum into the targets): the plain indexing and ``bmm`` values, and gradients that pass
    gradcheck (float64), for one node set (a block within a level) and for two (a sampling
    block)."""
    from orbitgrasp.model.nn._edge_ops import edge_aggregate, edge_messages
    from orbitgrasp.model.nn._layout import EdgeLayout, edge_wigner

    torch.manual_seed(5)
    lay = EdgeLayout(2, 1)
    x_src = torch.randn(7, 9, 3, dtype=torch.float64, requires_grad=True)
    x_dst = x_src if same else torch.randn(5, 9, 3, dtype=torch.float64, requires_grad=True)
    src = torch.randint(0, 7, (11,))
    dst = torch.sort(torch.randint(0, x_dst.shape[0], (11,))).values
    d = edge_wigner(torch.randn(11, 3, dtype=torch.float64), lay)
    plain = d @ torch.cat([x_src[src], x_dst[dst]], -1)
    torch.testing.assert_close(edge_messages(x_src, x_dst, src, dst, d), plain)
    with torch.no_grad():
        torch.testing.assert_close(edge_messages(x_src, x_dst, src, dst, d), plain)
    if same:
        assert torch.autograd.gradcheck(lambda a: edge_messages(a, a, src, dst, d), (x_src,))
    else:
        assert torch.autograd.gradcheck(lambda a, b: edge_messages(a, b, src, dst, d), (x_src, x_dst))
    values = torch.randn(11, lay.num_kept, 6, dtype=torch.float64, requires_grad=True)
    n = x_dst.shape[0]
    expected = torch.zeros(n, 9, 6, dtype=torch.float64).index_add(0, dst, d.transpose(1, 2) @ values)
    f64 = torch.float64
    torch.testing.assert_close(edge_aggregate(values, d, dst, n, f64), expected)
    assert torch.autograd.gradcheck(lambda v: edge_aggregate(v, d, dst, n, f64), (values,))


@pytest.mark.parametrize("extra, bias", [(2, True), (0, True), (0, False)])
def test_so2_convolution_without_radial_weights_has_exact_gradients(extra: int, bias: bool) -> None:
    """The hand-written backward pass of the plain SO(2) convolution (the attention's second
    one), with and without extra invariants and bias: gradcheck in float64, and the same
    values with and without gradients."""
    torch.manual_seed(3)
    conv = SO2Convolution(3, 2, 3, 4, extra_m0_channels=extra, bias=bias).double()
    x = torch.randn(6, conv.layout.num_kept, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, *params: conv(a), (x, *conv.parameters()))
    with torch.no_grad():
        y_ng, extra_ng = conv(x.clone())
    y, extra_out = conv(x)
    torch.testing.assert_close(y, y_ng)
    torch.testing.assert_close(extra_out, extra_ng)
    assert extra_out.shape == (6, extra)


def test_so2_convolution_with_radial_weights_has_exact_gradients() -> None:
    """The radial product is recomputed in the backward pass; gradcheck in float64."""
    torch.manual_seed(2)
    conv = SO2Convolution(2, 2, 3, 2, extra_m0_channels=2).double()
    kept = conv.layout.num_kept
    x = torch.randn(5, kept, 3, dtype=torch.float64, requires_grad=True)
    radial = torch.randn(5, kept, 3, dtype=torch.float64, requires_grad=True)

    # The parameters are passed so that gradcheck perturbs them (they are conv's own tensors).
    assert torch.autograd.gradcheck(lambda a, r, *params: conv(a, r), (x, radial, *conv.parameters()))
    with torch.no_grad():
        y_ng, extra_ng = conv(x.clone(), radial)
    y, extra = conv(x, radial)
    torch.testing.assert_close(y, y_ng)
    torch.testing.assert_close(extra, extra_ng)


def test_grid_blocks_fit_the_cache_on_cpu_and_are_whole_elsewhere() -> None:
    from orbitgrasp.model.nn._activation import GRID_BLOCK_BYTES, grid_block_rows

    assert grid_block_rows(35, 64, torch.empty(0)) == GRID_BLOCK_BYTES // (35 * 64 * 4)
    assert grid_block_rows(35, 64, torch.empty(0, dtype=torch.bfloat16)) == GRID_BLOCK_BYTES // (35 * 64 * 2)
    assert grid_block_rows(10**7, 10**3, torch.empty(0)) == 1
    assert grid_block_rows(35, 64, torch.empty(0, device="meta")) >= 2**40


def test_compact_radial_weights_match_the_expanded_ones_with_exact_gradients() -> None:
    """A :class:`RadialLayer` gives one weight row per ``(|m|, l)``, shared by ``+m`` and
    ``-m``: the convolution with it equals the one with those rows expanded onto the kept
    layout (``EdgeLayout.radial_rows``), with and without gradients, and its hand-written
    backward pass passes gradcheck in float64."""
    from orbitgrasp.model.nn._so2_conv import RadialLayer

    torch.manual_seed(4)
    conv = SO2Convolution(2, 2, 3, 2, extra_m0_channels=2).double()
    lay = conv.layout
    e, h, c = 5, 4, 3
    f64 = torch.float64
    x = torch.randn(e, lay.num_kept, c, dtype=f64, requires_grad=True)
    hidden = torch.randn(e, h, dtype=f64, requires_grad=True)
    weight = torch.randn(lay.radial_size * c, h, dtype=f64, requires_grad=True)
    bias = torch.randn(lay.radial_size * c, dtype=f64, requires_grad=True)

    def expanded(a, hd, w, b):
        full = (hd @ w.T + b).view(e, lay.radial_size, c)[:, list(lay.radial_rows)]
        return conv(a, full)

    def compact(a, hd, w, b):
        return conv(a, RadialLayer(hd, w, b))

    args = (x, hidden, weight, bias)
    for got, want in zip(compact(*args), expanded(*args)):
        torch.testing.assert_close(got, want)
    with torch.no_grad():
        y_ng, extra_ng = compact(x.clone(), hidden, weight, bias)
    y, extra = compact(*args)
    torch.testing.assert_close(y, y_ng)
    torch.testing.assert_close(extra, extra_ng)
    assert torch.autograd.gradcheck(lambda *a: compact(*a[:4]), (*args, *conv.parameters()))
    # +m and -m rows share their weights: the expanded map repeats each compact row
    assert sorted(set(lay.radial_rows)) == list(range(lay.radial_size))
    assert len(lay.radial_rows) == lay.num_kept


def test_edges_into_keeps_every_incoming_edge_of_the_targets_in_order():
    gen = torch.Generator().manual_seed(0)
    pos = torch.rand(30, 3, generator=gen, dtype=torch.float64)
    dst = torch.sort(torch.randint(0, 30, (200,), generator=gen)).values
    src = torch.randint(0, 30, (200,), generator=gen)
    keep = src != dst
    edges = build_edge_set(src[keep], dst[keep], pos, pos, 2.0, EdgeLayout(2, 2), 16)
    targets = torch.tensor([2, 3, 11, 29])
    sub = edges_into(edges, targets)
    assert sub.num_dst == 4 and sub.num_src == 30 and not sub.shared
    for t, row in enumerate(targets.tolist()):
        m = edges.dst == row
        assert torch.equal(sub.src[sub.dst == t], edges.src[m])
        assert torch.equal(sub.vectors[sub.dst == t], edges.vectors[m])
    assert torch.equal(sub.dst, torch.sort(sub.dst).values)  # still sorted by target
    assert sub.num_edges == int(torch.isin(edges.dst, targets).sum())

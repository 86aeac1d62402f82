"""Pictures of grasps as PNG: a cloud with its grasps, and one point's quality on S^2.

- :func:`render_grasps`: the cloud (coloured by height, or by a per-point value such as
  the point quality) and each grasp as a gripper outline coloured by its quality.
- :func:`render_quality_sphere`: one point's grasp-quality function on the sphere of
  approach directions (a 3-D sphere and an equal-area Mollweide map), its orbit (the
  approaches perpendicular to the normal) and the chosen approach, as in the paper's figure.
- :func:`gripper_segments`: the outline's line segments in the world frame.

The outline is drawn from the gripper's dimensions in the hand frame of
:mod:`orbitgrasp.model.grasp` (z = approach, y = closing, origin = TCP): two fingers of
``finger_depth`` ending ``tip_ahead_of_tcp`` ahead of the TCP at ``y = +-width / 2``,
the palm joining their roots, and a stem back to the flange (``tcp_to_hand_origin``
behind the TCP). Qualities are evaluated with the project's SH basis
(:func:`orbitgrasp.model.orbit.orbit_logits`), ``sigmoid(c . Y(r))`` as in detection.

matplotlib (the ``viz`` extra) is imported when a function runs; figures are drawn on an
Agg canvas without pyplot, so nothing global changes. The same input gives the same bytes
(for one matplotlib version): nothing is random, large clouds are thinned by a fixed stride.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from .detection import Grasps
from .grasp import PANDA, GripperSpec
from .orbit import orbit_directions, orbit_logits

__all__ = ["agg_figure", "gripper_segments", "png_bytes", "render_grasps", "render_quality_sphere"]

#: Colour map of grasp qualities (red: low, green: high) and of per-point values.
GRASP_CMAP = "RdYlGn"
POINT_CMAP = "magma"
#: The colour of a highlighted grasp (e.g. the one the benchmark executed).
HIGHLIGHT_COLOR = "#1f5fff"
#: Default view (elevation, azimuth) in degrees.
DEFAULT_VIEW = (35.0, -60.0)
#: With ``focus="objects"``: points less than this (metres) above the table are not objects,
#: and the framed box reaches this much beyond the objects and the grasps.
OBJECT_HEIGHT_MIN = 0.01
FOCUS_MARGIN = 0.03
#: ... and the objects' box spans these quantiles of their points (stray points left out).
OBJECT_QUANTILES = (0.02, 0.98)


def _mpl() -> Any:
    """matplotlib, or an ImportError that names the extra to install."""
    try:
        import matplotlib
        import mpl_toolkits.mplot3d  # noqa: F401  (registers the 3-D projection)
        from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: F401
        from matplotlib.figure import Figure  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "rendering needs matplotlib: pip install 'orbitgrasp[viz]' (or matplotlib>=3.8)"
        ) from exc
    return matplotlib


def agg_figure(size: tuple[int, int], dpi: int = 100) -> tuple[Any, Any]:
    """``(matplotlib, Figure)``: a figure of ``size`` pixels on its own Agg canvas (no pyplot)."""
    mpl = _mpl()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    return mpl, fig


def png_bytes(fig: Any, out: str | Path | None = None) -> bytes:
    """The figure as PNG bytes (no metadata that varies), also written to ``out`` if given."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    data = buf.getvalue()
    if out is not None:
        Path(out).write_bytes(data)
    return data


def gripper_segments(
    poses: np.ndarray, widths: np.ndarray | float | None = None, gripper: GripperSpec = PANDA
) -> np.ndarray:
    """Line segments of gripper outlines in the world frame: ``(G, 4, 4) -> (G, 4, 2, 3)``.

    Per grasp: the two fingers (tip to root, at ``y = -w/2`` and ``+w/2``), the palm
    (root to root) and the stem (palm centre to the flange), in the hand frame of
    :mod:`orbitgrasp.model.grasp` mapped by ``T_world_grasp``. ``widths``: ``(G,)`` or
    one opening (default ``gripper.max_opening``).
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    g = poses.shape[0]
    w = np.broadcast_to(np.asarray(gripper.max_opening if widths is None else widths, dtype=np.float64), (g,))
    tip = gripper.tip_ahead_of_tcp
    root = tip - gripper.finger_depth
    half = w / 2.0
    zero = np.zeros(g)
    local = np.stack(
        [
            np.stack([[zero, -half, zero + tip], [zero, -half, zero + root]]),
            np.stack([[zero, half, zero + tip], [zero, half, zero + root]]),
            np.stack([[zero, -half, zero + root], [zero, half, zero + root]]),
            np.stack([[zero, zero, zero + root], [zero, zero, zero - gripper.tcp_to_hand_origin]]),
        ]
    )  # (4 segments, 2 ends, 3 coords, G)
    local = np.moveaxis(local, -1, 0)  # (G, 4, 2, 3)
    return np.einsum("gij,gsej->gsei", poses[:, :3, :3], local) + poses[:, None, None, :3, 3]


def _as_grasps(grasps: Grasps | np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``(poses (G, 4, 4), widths or None, qualities or None)``."""
    if grasps is None:
        return np.zeros((0, 4, 4)), None, None
    if isinstance(grasps, Grasps):
        return grasps.poses, np.asarray(grasps.widths, dtype=np.float64), np.asarray(grasps.qualities, dtype=np.float64)
    poses = np.asarray(grasps, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"grasps must be Grasps or poses of shape (G, 4, 4), got {poses.shape}")
    return poses, None, None


def _thin(n: int, max_points: int) -> np.ndarray:
    """A fixed stride of at most ``max_points`` rows of ``n`` (no randomness)."""
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(np.int64))


def _view_from_camera(camera: Sequence[float], centre: np.ndarray) -> tuple[float, float]:
    d = np.asarray(camera, dtype=np.float64) - centre
    if not np.isfinite(d).all() or np.linalg.norm(d) < 1e-9:
        raise ValueError(f"camera must be a finite position away from the cloud, got {camera}")
    return math.degrees(math.atan2(d[2], math.hypot(d[0], d[1]))), math.degrees(math.atan2(d[1], d[0]))


def _cube(pts: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and half-extent of the cube the plot shows around ``pts`` ``(K, 3)``."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return (lo + hi) / 2.0, max(float((hi - lo).max()) / 2.0, 1e-3) * 1.05


def objects_extent(
    points: np.ndarray, segments: np.ndarray, table_height: float | None, margin: float = FOCUS_MARGIN
) -> np.ndarray:
    """Two corners ``(2, 3)`` of the box around the objects and the grasps, world frame, metres.

    The objects are the points more than :data:`OBJECT_HEIGHT_MIN` above ``table_height``
    (``None``: no points count, the grasps alone frame the picture), between the
    :data:`OBJECT_QUANTILES` of their coordinates (stray points left out); the grasps are
    their outlines' ends ``segments`` ``(G, S, 2, 3)``, all of them. The box reaches
    ``margin`` beyond both. With neither objects nor grasps: the box around every point.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    parts = [np.asarray(segments, dtype=np.float64).reshape(-1, 3)]
    if table_height is not None:
        objects = pts[pts[:, 2] > table_height + OBJECT_HEIGHT_MIN]
        if len(objects):
            parts.append(np.quantile(objects, OBJECT_QUANTILES, axis=0))
    inside = np.concatenate(parts)
    if not len(inside):
        inside = pts if len(pts) else np.zeros((1, 3))
        margin = 0.0
    return np.stack([inside.min(axis=0) - margin, inside.max(axis=0) + margin])


def _cube_limits(ax: Any, pts: np.ndarray) -> None:
    centre, half = _cube(pts)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))


def render_grasps(
    points: np.ndarray,
    grasps: Grasps | np.ndarray | None = None,
    *,
    qualities: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    highlight: int | None = None,
    title: str | None = None,
    view: tuple[float, float] | None = None,
    camera: Sequence[float] | None = None,
    quality_range: tuple[float, float] | None = (0.0, 1.0),
    focus: Literal["all", "objects"] = "all",
    table_height: float | None = None,
    color_range: tuple[float, float] | None = None,
    color_label: str = "point value (grey: none)",
    size: tuple[int, int] = (900, 700),
    dpi: int = 100,
    max_points: int = 20_000,
    gripper: GripperSpec = PANDA,
    out: str | Path | None = None,
) -> bytes:
    """A PNG of a cloud ``(N, 3)`` (z-up, metres) and grasps drawn as gripper outlines.

    Args:
        grasps: :class:`~orbitgrasp.model.detection.Grasps` (poses, widths and qualities),
            poses ``(G, 4, 4)`` ``T_world_grasp``, or ``None`` (the cloud alone).
        qualities: ``(G,)`` colours of the grasps (default: the grasps' qualities; poses
            without qualities are drawn in one colour).
        colors: per point: ``(N,)`` values drawn with a heat map (NaN grey), or ``(N, 3|4)``
            RGB(A) in [0, 1]; ``None``: shades of grey by height.
        highlight: index of a grasp drawn thicker, in :data:`HIGHLIGHT_COLOR`.
        view: ``(elevation, azimuth)`` degrees; ``camera``: a position to look from
            (overrides ``view``); default :data:`DEFAULT_VIEW`.
        quality_range: colour range of the qualities; ``None``: their min and max.
        focus: ``"all"``: frame every point and grasp; ``"objects"``: frame the objects
            (the points above ``table_height``) and the grasps (:func:`objects_extent`),
            leaving out the points beyond, so that a tabletop does not shrink them.
        table_height: z of the table (metres), for ``focus="objects"``.
        color_range, color_label: range (``None``: the values' min and max) and colour-bar
            label of per-point values.
        size: pixels ``(width, height)`` at ``dpi``.
        max_points: larger clouds are thinned by a fixed stride.
        out: also write the PNG there.

    Returns:
        The PNG's bytes.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    poses, widths, grasp_q = _as_grasps(grasps)
    if qualities is not None:
        grasp_q = np.asarray(qualities, dtype=np.float64).reshape(-1)
        if grasp_q.shape[0] != poses.shape[0]:
            raise ValueError(f"qualities must have {poses.shape[0]} entries, got {grasp_q.shape[0]}")
    if colors is not None and np.asarray(colors).shape[0] != pts.shape[0]:
        raise ValueError(f"colors must have one row per point ({pts.shape[0]}), got {np.asarray(colors).shape}")
    if highlight is not None and not 0 <= highlight < poses.shape[0]:
        raise ValueError(f"highlight must index one of the {poses.shape[0]} grasps, got {highlight}")

    mpl, fig = agg_figure(size, dpi)
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    ax = fig.add_axes((0.0, 0.1, 0.84, 0.82), projection="3d", computed_zorder=False)
    segments = gripper_segments(poses, widths, gripper) if len(poses) else np.zeros((0, 4, 2, 3))
    if focus == "objects":
        extent = objects_extent(pts, segments, table_height)
        centre, half = _cube(extent)
        framed = np.flatnonzero((np.abs(pts - centre) <= half).all(axis=1))
        keep = framed[_thin(len(framed), max_points)]
        shown = pts[keep]
    elif focus == "all":
        keep = _thin(pts.shape[0], max_points)
        shown = pts[keep]
        extent = np.concatenate([shown, segments.reshape(-1, 3)]) if len(shown) or len(segments) else np.zeros((1, 3))
    else:
        raise ValueError(f"focus must be 'all' or 'objects', got {focus!r}")
    marker = float(np.clip(30_000.0 / max(len(shown), 1), 0.5, 6.0))
    if len(shown):
        if colors is None:
            z = shown[:, 2]
            shade = (z - z.min()) / max(float(np.ptp(z)), 1e-9)
            ax.scatter(*shown.T, c=shade, cmap="Greys", vmin=-0.6, vmax=1.3, s=marker, linewidths=0,
                       depthshade=False)
        else:
            c = np.asarray(colors, dtype=np.float64)[keep]
            if c.ndim == 1:
                finite = np.isfinite(c)
                ax.scatter(*shown[~finite].T, color="0.75", s=marker, linewidths=0, depthshade=False)
                if finite.any():
                    lo, hi = color_range if color_range is not None else (None, None)
                    sc = ax.scatter(*shown[finite].T, c=c[finite], cmap=POINT_CMAP, vmin=lo, vmax=hi, s=marker,
                                    linewidths=0, depthshade=False)
                    cax = fig.add_axes((0.25, 0.06, 0.4, 0.018))
                    fig.colorbar(sc, cax=cax, orientation="horizontal", label=color_label)
            else:
                ax.scatter(*shown.T, color=np.clip(c, 0.0, 1.0), s=marker, linewidths=0, depthshade=False)
    if len(segments):
        cmap = mpl.colormaps[GRASP_CMAP]
        if grasp_q is None:
            grasp_colors = np.tile(mpl.colors.to_rgba("#d62728"), (len(poses), 1))
        else:
            lo, hi = quality_range if quality_range is not None else (float(grasp_q.min()), float(grasp_q.max()))
            norm = mpl.colors.Normalize(vmin=lo, vmax=hi if hi > lo else lo + 1e-6)
            grasp_colors = cmap(norm(grasp_q))
            sm = mpl.cm.ScalarMappable(norm=norm, cmap=cmap)
            cax = fig.add_axes((0.88, 0.15, 0.025, 0.65))
            fig.colorbar(sm, cax=cax, label="grasp quality")
        order = np.arange(len(poses))[::-1]  # best (first) drawn last, on top
        lines = segments[order].reshape(-1, 2, 3)
        line_colors = np.repeat(grasp_colors[order], segments.shape[1], axis=0)
        ax.add_collection3d(Line3DCollection(lines, colors="black", linewidths=3.0, zorder=3))
        ax.add_collection3d(Line3DCollection(lines, colors=line_colors, linewidths=1.8, zorder=3))
        if highlight is not None:
            ax.add_collection3d(
                Line3DCollection(segments[highlight], colors=HIGHLIGHT_COLOR, linewidths=3.5, zorder=4)
            )
    _cube_limits(ax, extent)
    centre = extent.mean(axis=0)
    elev, azim = _view_from_camera(camera, centre) if camera is not None else (view or DEFAULT_VIEW)
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.set_zlabel("z (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    head = f"{len(pts)} points, {len(poses)} grasps"
    if grasp_q is not None and len(grasp_q):
        head += f" (best quality {grasp_q.max():.3f})"
    fig.suptitle(title or head, fontsize=11)
    if title:
        fig.text(0.5, 0.93, head, ha="center", fontsize=8, color="0.35")
    return png_bytes(fig, out)


def _sigmoid_quality(coefficients: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """``sigmoid(c . Y(r))`` at unit directions ``(..., 3)`` with the project's SH basis."""
    c = torch.as_tensor(np.asarray(coefficients, dtype=np.float64))[None]
    d = torch.as_tensor(np.asarray(directions, dtype=np.float64).reshape(1, -1, 3))
    return torch.sigmoid(orbit_logits(c, d)).numpy().reshape(np.shape(directions)[:-1])


def _unit(v: Sequence[float], name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all() or np.linalg.norm(a) < 1e-9:
        raise ValueError(f"{name} must be a finite, non-zero 3-vector, got {v}")
    return a / np.linalg.norm(a)


def _lon_lat(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.arctan2(d[..., 1], d[..., 0]), np.arcsin(np.clip(d[..., 2], -1.0, 1.0))


def _break_wraps(lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Insert NaN where a closed curve jumps across longitude +-pi (for a map plot)."""
    lon, lat = np.append(lon, lon[0]), np.append(lat, lat[0])
    jumps = np.flatnonzero(np.abs(np.diff(lon)) > math.pi) + 1
    return np.insert(lon, jumps, np.nan), np.insert(lat, jumps, np.nan)


def render_quality_sphere(
    coefficients: np.ndarray,
    normal: Sequence[float],
    *,
    approach: Sequence[float] | None = None,
    orbit_samples: int = 36,
    title: str | None = None,
    resolution: int = 90,
    size: tuple[int, int] = (1100, 480),
    dpi: int = 100,
    out: str | Path | None = None,
) -> bytes:
    """A PNG of one point's grasp quality over approach directions ``r`` on S^2.

    Left: the sphere coloured by ``sigmoid(c . Y(r))``, seen from between the normal and
    the chosen approach, with the normal, the orbit (``n . r = 0``) and the approach;
    right: the same function on an equal-area (Mollweide) map of longitude
    ``atan2(r_y, r_x)`` and latitude ``asin(r_z)``.

    Args:
        coefficients: ``((lmax + 1) ** 2,)`` real SH coefficients of the point
            (conventions: :mod:`orbitgrasp.model.so3`).
        normal: the point's outward normal.
        approach: the chosen approach direction (e.g. the detected grasp's hand z);
            default: the best of ``orbit_samples`` directions on the orbit.
        resolution: latitude rows of the evaluation grid (twice as many longitudes).

    Returns:
        The PNG's bytes.
    """
    coeffs = np.asarray(coefficients, dtype=np.float64).reshape(-1)
    if not np.isfinite(coeffs).all():
        raise ValueError("coefficients are not finite (a point without a prediction?)")
    n = _unit(normal, "normal")
    n_t = torch.as_tensor(n)[None]
    circle = orbit_directions(n_t, 360)[0].numpy()
    samples = orbit_directions(n_t, orbit_samples)[0].numpy()
    sample_q = _sigmoid_quality(coeffs, samples)
    if approach is None:
        a = samples[int(np.argmax(sample_q))]
    else:
        a = _unit(approach, "approach")
    a_q = float(_sigmoid_quality(coeffs, a[None])[0])

    lat = np.linspace(-math.pi / 2, math.pi / 2, resolution + 1)
    lon = np.linspace(-math.pi, math.pi, 2 * resolution + 1)
    lon_g, lat_g = np.meshgrid(lon, lat)
    grid = np.stack([np.cos(lat_g) * np.cos(lon_g), np.cos(lat_g) * np.sin(lon_g), np.sin(lat_g)], axis=-1)
    q = _sigmoid_quality(coeffs, grid)
    centres = (grid[:-1, :-1] + grid[1:, 1:] + grid[:-1, 1:] + grid[1:, :-1]) / 4.0
    q_faces = _sigmoid_quality(coeffs, centres / np.linalg.norm(centres, axis=-1, keepdims=True))

    mpl, fig = agg_figure(size, dpi)
    norm = mpl.colors.Normalize(vmin=float(q.min()), vmax=max(float(q.max()), float(q.min()) + 1e-6))
    cmap = mpl.colormaps["viridis"]

    ax = fig.add_axes((0.0, 0.02, 0.42, 0.86), projection="3d", computed_zorder=False)
    look = n * 0.7 + a * 0.45 + np.cross(n, a) * 0.55  # the orbit as an ellipse, the approach in front
    look /= np.linalg.norm(look)
    ax.plot_surface(*np.moveaxis(grid, -1, 0), facecolors=cmap(norm(q_faces)), rstride=1, cstride=1,
                    shade=False, linewidth=0, antialiased=False, zorder=1)
    front = circle @ look >= -0.05
    ring = circle * 1.01
    for part, style in ((front, "-"), (~front, ":")):
        pts = np.where(part[:, None], ring, np.nan)
        ax.plot(*pts.T, color="white", linestyle=style, linewidth=2.0 if style == "-" else 1.0, zorder=3)
    ax.plot(*np.stack([n, n * 1.6]).T, color="black", linewidth=2.0, zorder=4)
    ax.text(*(n * 1.7), "n", fontsize=11, zorder=5)
    ax.plot(*np.stack([a * 1.0, a * 1.45]).T, color="#ff2d2d", linewidth=2.5, zorder=4)
    ax.scatter(*(a * 1.01), color="#ff2d2d", s=60, marker="*", zorder=5, depthshade=False)
    ax.text(*(a * 1.55), "approach", fontsize=9, color="#b00000", zorder=5)
    ax.set_xlim(-1.1, 1.1)
    ax.set_ylim(-1.1, 1.1)
    ax.set_zlim(-1.1, 1.1)
    ax.set_box_aspect((1.0, 1.0, 1.0))
    ax.view_init(elev=math.degrees(math.asin(np.clip(look[2], -1.0, 1.0))),
                 azim=math.degrees(math.atan2(look[1], look[0])))
    ax.set_axis_off()

    mp = fig.add_axes((0.45, 0.12, 0.45, 0.72), projection="mollweide")
    mp.pcolormesh(lon, lat, q_faces, cmap=cmap, norm=norm, shading="flat", rasterized=True)
    c_lon, c_lat = _break_wraps(*_lon_lat(circle))
    mp.plot(c_lon, c_lat, color="white", linewidth=1.8, label="orbit (n . r = 0)")
    s_lon, s_lat = _lon_lat(samples)
    mp.scatter(s_lon, s_lat, c=sample_q, cmap=cmap, norm=norm, s=14, edgecolors="white", linewidths=0.5, zorder=3)
    n_lon, n_lat = _lon_lat(n)
    mp.scatter([n_lon], [n_lat], color="black", marker="x", s=50, zorder=4, label="normal n")
    a_lon, a_lat = _lon_lat(a)
    mp.scatter([a_lon], [a_lat], color="#ff2d2d", marker="*", s=160, edgecolors="black", linewidths=0.6,
               zorder=5, label=f"approach (q = {a_q:.3f})")
    mp.grid(True, color="0.6", linewidth=0.4)
    mp.tick_params(labelsize=7)
    mp.legend(loc="lower center", bbox_to_anchor=(0.5, -0.32), ncol=3, fontsize=8, frameon=False)
    cax = fig.add_axes((0.91, 0.18, 0.015, 0.6))
    fig.colorbar(mpl.cm.ScalarMappable(norm=norm, cmap=cmap), cax=cax, label="grasp quality")
    lmax = math.isqrt(len(coeffs)) - 1
    fig.suptitle(title or "grasp quality over approach directions", fontsize=11)
    fig.text(0.5, 0.91, f"L = {lmax}; best on the orbit {sample_q.max():.3f}, range on S² "
             f"{q.min():.3f}-{q.max():.3f}", ha="center", fontsize=8, color="0.35")
    return png_bytes(fig, out)

"""The VGN / EdgeGrasp perception: depth images fused into a TSDF, its surface as the cloud.

:class:`TSDFVolume` is a truncated signed distance volume over the workspace cube
(``size`` metres from ``origin``, ``resolution`` voxels a side; VGN: 0.3 m, 180 voxels,
truncation 4 voxels). :meth:`TSDFVolume.integrate` fuses one depth image (weighted running
mean, each observed voxel weight 1; only the band of voxels within the truncation distance
of the view's points is visited), :meth:`TSDFVolume.surface_points` returns the zero
crossings between neighbouring observed voxels along the three axes, linearly
interpolated (the vertices marching cubes would place), with the TSDF gradient there as an
outward normal. :func:`observe_tsdf` is the whole observation: render each camera, add
Gaussian noise to the depth values (0.8 mm in that protocol), fuse, extract, crop
(``x, y`` in [0.02, 0.28], ``z >= 0.055`` above the workspace origin), and give each point
the view that faces it (for orienting normals towards a camera).

World frame, metres; the workspace origin is the table's corner (the table top at z = 0.05).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .bullet import World
from .camera import Camera, DepthImage, Observation, camera_list, render

__all__ = ["VGN_CROP", "TSDFConfig", "TSDFVolume", "observe_tsdf"]

#: The VGN / EdgeGrasp crop of the extracted cloud: (lower, upper) corners, metres.
VGN_CROP = ((0.02, 0.02, 0.055), (0.28, 0.28, np.inf))


@dataclass(frozen=True)
class TSDFConfig:
    """The volume: ``resolution``\\ :sup:`3` voxels over a ``size`` cube at ``origin``."""

    size: float = 0.3
    resolution: int = 180
    trunc_voxels: float = 4.0
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def voxel(self) -> float:
        return self.size / self.resolution

    @property
    def truncation(self) -> float:
        return self.trunc_voxels * self.voxel


class TSDFVolume:
    """A TSDF over the workspace cube; ``tsdf`` in [-1, 1] (positive in front of surfaces)."""

    def __init__(self, config: TSDFConfig = TSDFConfig()) -> None:
        self.config = config
        n = config.resolution
        self.tsdf = np.ones((n, n, n), dtype=np.float32)
        self.weight = np.zeros((n, n, n), dtype=np.float32)
        self._origin = np.asarray(config.origin, dtype=np.float64)

    def _centres(self, flat: np.ndarray) -> np.ndarray:
        """``(len(flat), 3)`` float32 world centres of the voxels with C-order indices ``flat``."""
        n = self.config.resolution
        ijk = np.stack(np.unravel_index(flat, (n, n, n)), axis=1).astype(np.float32)
        return (ijk + 0.5) * np.float32(self.config.voxel) + self._origin.astype(np.float32)

    def _band(self, cam: Camera, depth: np.ndarray) -> np.ndarray:
        """Flat indices of the voxels within the truncation distance of an observed point:
        the only ones whose value can take part in a zero crossing."""
        k = cam.intrinsics
        rows, cols = np.nonzero(depth > 0)
        z = depth[rows, cols].astype(np.float64)
        c = np.stack([(cols - k.cx) * z / k.fx, (rows - k.cy) * z / k.fy, z], axis=1)
        t = cam.t_world_camera
        world = c @ t[:3, :3].T + t[:3, 3]
        n = self.config.resolution
        ijk = np.floor((world - self._origin) / self.config.voxel).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < n), axis=1)
        occupied = np.zeros((n, n, n), dtype=bool)
        occupied[tuple(ijk[ok].T)] = True
        reach = int(np.ceil(self.config.trunc_voxels)) + 1
        band = ndimage.maximum_filter(occupied.view(np.uint8), size=2 * reach + 1, mode="constant")
        return np.flatnonzero(band)

    def integrate(self, image: DepthImage, depth: np.ndarray | None = None) -> None:
        """Fuse one depth image (``depth``: the values to use, e.g. noisy; default the image's)."""
        cam = image.camera
        k = cam.intrinsics
        d_img = image.depth if depth is None else depth
        t_cw = np.linalg.inv(cam.t_world_camera)
        band = self._band(cam, d_img)
        pts = self._centres(band)
        c = pts @ t_cw[:3, :3].T.astype(np.float32) + t_cw[:3, 3].astype(np.float32)
        z = c[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(k.fx * c[:, 0] / z + k.cx).astype(np.int64)  # pixel (u, v) centred at (u, v)
            v = np.rint(k.fy * c[:, 1] / z + k.cy).astype(np.int64)
        inside = (z > 0) & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        sel = np.flatnonzero(inside)
        idx = band[sel]
        d = d_img[v[sel], u[sel]].astype(np.float64)
        sdf = d - z[sel]
        trunc = self.config.truncation
        keep = (d > 0) & (sdf >= -trunc)
        idx, sdf = idx[keep], sdf[keep]
        value = np.minimum(1.0, sdf / trunc).astype(np.float32)
        flat_t, flat_w = self.tsdf.reshape(-1), self.weight.reshape(-1)
        w = flat_w[idx]
        flat_t[idx] = (flat_t[idx] * w + value) / (w + 1.0)
        flat_w[idx] = w + 1.0

    def _gradient(self, ijk: np.ndarray) -> np.ndarray:
        """Central-difference TSDF gradient at integer voxel indices ``(M, 3)`` (one-sided at the faces)."""
        n = self.config.resolution
        out = np.empty((len(ijk), 3), dtype=np.float64)
        for axis in range(3):
            hi, lo = ijk.copy(), ijk.copy()
            hi[:, axis] = np.minimum(ijk[:, axis] + 1, n - 1)
            lo[:, axis] = np.maximum(ijk[:, axis] - 1, 0)
            span = (hi[:, axis] - lo[:, axis]) * self.config.voxel
            out[:, axis] = (self.tsdf[tuple(hi.T)] - self.tsdf[tuple(lo.T)]) / np.maximum(span, 1e-12)
        return out

    def surface_points(self) -> tuple[np.ndarray, np.ndarray]:
        """``(points (M, 3), normals (M, 3))``: the zero crossings between observed neighbours."""
        t, w = self.tsdf, self.weight
        voxel = self.config.voxel
        points, grads = [], []
        for axis in range(3):
            a = [slice(None)] * 3
            b = [slice(None)] * 3
            a[axis], b[axis] = slice(0, -1), slice(1, None)
            ta, tb = t[tuple(a)], t[tuple(b)]
            ok = (w[tuple(a)] > 0) & (w[tuple(b)] > 0) & ((ta > 0) != (tb > 0)) & (np.abs(ta - tb) < 1.5)
            ijk = np.stack(np.nonzero(ok), axis=1)
            va, vb = ta[tuple(ijk.T)], tb[tuple(ijk.T)]
            frac = (va / (va - vb)).astype(np.float64)
            base = ijk.astype(np.float64)
            base[:, axis] += frac
            points.append((base + 0.5) * voxel + self._origin)
            step = np.zeros(3, dtype=np.int64)
            step[axis] = 1
            ga, gb = self._gradient(ijk), self._gradient(ijk + step)
            grads.append(ga + (gb - ga) * frac[:, None])
        p = np.concatenate(points)
        g = np.concatenate(grads)
        norm = np.linalg.norm(g, axis=1, keepdims=True)
        return p, np.divide(g, norm, out=np.zeros_like(g), where=norm > 0)


def observe_tsdf(
    world: World,
    cameras: Camera | Sequence[Camera],
    *,
    noise_std: float = 0.0008,
    rng: np.random.Generator | None = None,
    config: TSDFConfig = TSDFConfig(),
    crop: tuple[tuple[float, float, float], tuple[float, float, float]] | None = VGN_CROP,
) -> Observation:
    """Render, add depth noise, fuse into a TSDF, extract the surface and crop it.

    Each point's ``view_index`` is the camera that faces its surface normal most.

    Raises:
        ValueError: ``noise_std < 0``, or ``noise_std > 0`` without ``rng``.
    """
    cams = camera_list(cameras, noise_std, rng, "observe_tsdf")
    volume = TSDFVolume(config)
    for cam in cams:
        image = render(world, cam)
        depth = image.depth.astype(np.float64)
        if noise_std > 0.0:
            valid = depth > 0
            depth[valid] += rng.normal(0.0, noise_std, size=int(valid.sum()))
        volume.integrate(image, depth.astype(np.float32))
    points, normals = volume.surface_points()
    if crop is not None and len(points):
        lo, hi = (np.asarray(c, dtype=np.float64) for c in crop)
        inside = np.all((points >= lo) & (points <= hi), axis=1)
        points, normals = points[inside], normals[inside]
    positions = np.array([c.position for c in cams]).reshape(-1, 3)
    if len(points):
        towards = positions[None, :, :] - points[:, None, :]  # (N, V, 3)
        towards /= np.linalg.norm(towards, axis=2, keepdims=True)
        view = np.argmax(np.einsum("nvk,nk->nv", towards, normals), axis=1).astype(np.int32)
    else:
        view = np.zeros(0, np.int32)
    return Observation(
        points=points.astype(np.float32),
        bodies=np.full(len(points), -1, dtype=np.int32),
        view_index=view,
        camera_positions=positions,
        cameras=cams,
    )

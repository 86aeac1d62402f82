"""A synthetic single-view depth cloud of a tabletop scene, by numpy ray casting (no pybullet).

For the service's warm-up, benchmarks and tests: a finite table plane at z = 0.05 m and a
few boxes, cylinders and spheres resting on it, seen by the benchmark's single-view camera
(640 x 480, fx = fy = 450, looking at (0.15, 0.15, 0.15) from a distance of 1.75 x 0.3 m at
polar angle pi/3), with Gaussian point noise (0.5 mm) and a few percent of uniform
outliers. World frame, z-up, metres. Deterministic for a given seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["TABLE_HEIGHT", "SyntheticScene", "look_at_camera", "synthetic_depth_scene"]

#: World z of the table plane (the benchmark's), metres.
TABLE_HEIGHT = 0.05


@dataclass(frozen=True)
class SyntheticScene:
    """A ray-cast cloud and its ground truth.

    Attributes:
        points: ``(N, 3)`` float32 world points (surface hits with noise, then outliers).
        normals: ``(N, 3)`` float32 true unit surface normals of the hits, facing the
            camera; NaN rows for the outliers.
        is_outlier: ``(N,)`` bool, True for the planted outliers (the last rows).
        camera_position: ``(3,)`` float64 world position of the camera.
        table_height: world z of the table plane.
    """

    points: np.ndarray
    normals: np.ndarray
    is_outlier: np.ndarray
    camera_position: np.ndarray
    table_height: float


def look_at_camera(
    distance: float,
    polar: float,
    azimuth: float,
    target: tuple[float, float, float] = (0.15, 0.15, 0.15),
) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and ``R_world_cam`` (OpenCV axes: x right, y down, z forward).

    The camera sits at ``target + distance * (sin p cos a, sin p sin a, cos p)`` and looks at
    ``target``; ``polar`` is measured from world +z. Needs ``0 < polar < pi``.
    """
    t = np.asarray(target, dtype=np.float64)
    eye = t + distance * np.array(
        [math.sin(polar) * math.cos(azimuth), math.sin(polar) * math.sin(azimuth), math.cos(polar)]
    )
    z = (t - eye) / np.linalg.norm(t - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return eye, np.stack([x, y, z], axis=1)


def _hit_plane(o, d, z0, lo, hi):
    """Ray parameter of the finite horizontal rectangle ``z = z0``, ``lo <= xy <= hi``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z0 - o[2]) / d[:, 2]
    p = o[None, :2] + t[:, None] * d[:, :2]
    ok = (t > 0) & (p >= lo).all(axis=1) & (p <= hi).all(axis=1)
    return np.where(ok, t, np.inf), np.broadcast_to([0.0, 0.0, 1.0], d.shape)


def _hit_box(o, d, center, half, yaw):
    """Ray parameter and outward normal of a box rotated by ``yaw`` about z."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # R_world_box
    ol = rot.T @ (o - center)
    dl = d @ rot
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - ol) / dl
        t2 = (half - ol) / dl
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    t_near = np.nanmax(tmin, axis=1)
    t_far = np.nanmin(tmax, axis=1)
    ok = (t_near <= t_far) & (t_near > 0)
    axis = np.nanargmax(tmin, axis=1)
    n_local = np.zeros_like(d)
    rows = np.arange(len(d))
    n_local[rows, axis] = -np.sign(dl[rows, axis])
    return np.where(ok, t_near, np.inf), n_local @ rot.T


def _hit_cylinder(o, d, center_xy, radius, z0, z1):
    """Ray parameter and normal of a vertical cylinder (side and top cap)."""
    oc = o[:2] - np.asarray(center_xy)
    a = (d[:, :2] ** 2).sum(axis=1)
    b = 2.0 * (d[:, :2] @ oc)
    cc = oc @ oc - radius**2
    disc = b * b - 4 * a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    z = o[2] + t_side * d[:, 2]
    side_ok = (disc >= 0) & (t_side > 0) & (z >= z0) & (z <= z1)
    t_side = np.where(side_ok, t_side, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cap = (z1 - o[2]) / d[:, 2]
    pc = o[None, :2] + t_cap[:, None] * d[:, :2] - np.asarray(center_xy)
    cap_ok = (t_cap > 0) & ((pc**2).sum(axis=1) <= radius**2)
    t_cap = np.where(cap_ok, t_cap, np.inf)
    t = np.minimum(t_side, t_cap)
    p = o[None, :] + t_side[:, None] * d
    n_side = (
        np.concatenate([p[:, :2] - np.asarray(center_xy), np.zeros((len(d), 1))], axis=1) / radius
    )
    normal = np.where((t_cap < t_side)[:, None], np.array([0.0, 0.0, 1.0]), n_side)
    return t, normal


def _hit_sphere(o, d, center, radius):
    oc = o - center
    b = 2.0 * (d @ oc)
    cc = oc @ oc - radius**2
    disc = b * b - 4 * cc  # |d| = 1
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / 2
    ok = (disc >= 0) & (t > 0)
    t = np.where(ok, t, np.inf)
    with np.errstate(invalid="ignore"):
        normal = (o[None, :] + t[:, None] * d - center) / radius
    return t, normal


def synthetic_depth_scene(
    seed: int = 0,
    *,
    width: int = 640,
    height: int = 480,
    focal: float = 450.0,
    distance: float = 1.75 * 0.3,
    polar: float = math.pi / 3,
    azimuth: float = math.pi / 3,
    noise_std: float = 0.0005,
    outlier_fraction: float = 0.03,
    table_extent: tuple[float, float] = (-0.03, 0.33),
    depth_range: tuple[float, float] = (0.01, 2.0),
) -> SyntheticScene:
    """Ray-cast a tabletop scene (about 65k points with the defaults).

    Args:
        seed: seeds the object placement jitter, the noise and the outliers.
        width, height, focal: pinhole camera (principal point at the image centre).
        distance, polar, azimuth: camera placement about (0.15, 0.15, 0.15)
            (:func:`look_at_camera`).
        noise_std: isotropic Gaussian noise on each point, metres.
        outlier_fraction: outliers added, as a fraction of the surface hits, uniform in
            the box x, y in [-0.05, 0.35], z in [0.05, 0.4].
        table_extent: the table is the square ``table_extent`` x ``table_extent`` at z = 0.05.
        depth_range: hits with camera-frame depth outside are dropped.
    """
    rng = np.random.default_rng(seed)
    eye, r_wc = look_at_camera(distance, polar, azimuth)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d_cam = np.stack(
        [(u - width / 2) / focal, (v - height / 2) / focal, np.ones_like(u)], -1
    ).reshape(-1, 3)
    depth_per_t = 1.0 / np.linalg.norm(d_cam, axis=1)  # camera z per unit ray length
    d = (d_cam * depth_per_t[:, None]) @ r_wc.T  # unit world directions

    jitter = rng.uniform(-0.01, 0.01, size=(8, 2))
    h = TABLE_HEIGHT
    hits = [
        _hit_plane(eye, d, h, table_extent[0], table_extent[1]),
        _hit_box(
            eye,
            d,
            np.array([0.10 + jitter[0, 0], 0.10 + jitter[0, 1], h + 0.03]),
            np.array([0.03, 0.02, 0.03]),
            0.4,
        ),
        _hit_box(
            eye,
            d,
            np.array([0.20 + jitter[1, 0], 0.18 + jitter[1, 1], h + 0.015]),
            np.array([0.04, 0.025, 0.015]),
            -0.7,
        ),
        _hit_cylinder(eye, d, (0.18 + jitter[2, 0], 0.09 + jitter[2, 1]), 0.025, h, h + 0.08),
        _hit_cylinder(eye, d, (0.09 + jitter[3, 0], 0.21 + jitter[3, 1]), 0.015, h, h + 0.05),
        _hit_sphere(eye, d, np.array([0.14 + jitter[4, 0], 0.15 + jitter[4, 1], h + 0.035]), 0.035),
        _hit_box(
            eye,
            d,
            np.array([0.24 + jitter[5, 0], 0.08 + jitter[5, 1], h + 0.06]),
            np.array([0.02, 0.03, 0.06]),
            1.2,
        ),
        _hit_cylinder(eye, d, (0.05 + jitter[6, 0], 0.14 + jitter[6, 1]), 0.02, h, h + 0.1),
        _hit_sphere(eye, d, np.array([0.22 + jitter[7, 0], 0.25 + jitter[7, 1], h + 0.025]), 0.025),
    ]
    t_all = np.stack([t for t, _ in hits], axis=1)
    which = t_all.argmin(axis=1)
    t = t_all[np.arange(len(d)), which]
    depth = t * depth_per_t
    ok = np.isfinite(t) & (depth >= depth_range[0]) & (depth <= depth_range[1])
    normals = np.zeros_like(d)
    for i, (_, n) in enumerate(hits):
        sel = ok & (which == i)
        normals[sel] = n[sel] if n.shape == d.shape else n
    normals = normals[ok]
    normals[(normals * d[ok]).sum(axis=1) > 0] *= -1.0  # face the camera
    pts = eye + t[ok, None] * d[ok]
    pts = pts + rng.normal(0.0, noise_std, size=pts.shape)

    n_out = round(outlier_fraction * len(pts))
    out = rng.uniform([-0.05, -0.05, 0.05], [0.35, 0.35, 0.4], size=(n_out, 3))
    points = np.concatenate([pts, out]).astype(np.float32)
    all_normals = np.concatenate([normals, np.full((n_out, 3), np.nan)]).astype(np.float32)
    is_outlier = np.zeros(len(points), dtype=bool)
    is_outlier[len(pts) :] = True
    return SyntheticScene(points, all_normals, is_outlier, eye, TABLE_HEIGHT)

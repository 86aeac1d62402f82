"""Pinhole depth cameras, the protocol's viewpoints, and point-cloud observations.

Camera frame: the OpenCV optical convention, z forward (the viewing direction), x right,
y down in the image. ``Camera.t_world_camera`` is the 4x4 pose of that frame in the z-up
world (metres). Pixels follow OpenCV too: pixel ``(u, v)`` (column, row, row 0 at the
top) has its centre at image coordinates ``(u, v)``, so a camera-frame point ``(x, y, z)``
lands at ``u = fx x / z + cx``, ``v = fy y / z + cy``.

:meth:`Camera.view_gl` and :meth:`Camera.projection_gl` are the equivalent OpenGL
matrices (camera looking along -z, y up, depth mapped to the ``[near, far]`` z-buffer)
that :meth:`~.bullet.World.render` takes; :func:`render` turns the z-buffer back into
metric depth along the optical axis, and :func:`depth_to_points` back-projects it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from .bullet import World, invert, pose

__all__ = [
    "MULTI_VIEW_EULER_XYZ",
    "MULTI_VIEW_POSITIONS",
    "Camera",
    "DepthImage",
    "Intrinsics",
    "Observation",
    "camera_list",
    "depth_to_points",
    "look_at",
    "multi_view",
    "observe",
    "random_view",
    "render",
]

#: Multi-view camera positions (front, left, right), metres.
MULTI_VIEW_POSITIONS = ((0.55, 0.15, 0.25), (-0.16, 0.43, 0.25), (-0.16, -0.12, 0.25))
#: Their orientations R_world_camera as extrinsic x-y-z Euler angles (radians): each optical
#: axis is 72 degrees from straight down (18 degrees below the horizon).
MULTI_VIEW_EULER_XYZ = (
    (np.pi / 2.5, np.pi, -np.pi / 2),
    (np.pi / 2.5, np.pi, np.pi / 4),
    (np.pi / 2.5, np.pi, 3 * np.pi / 4),
)
_LOOK_AT = {"orbitgrasp": 0.15, "edgegrasp": 0.25}  # look-at height above the workspace origin


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics: image size (pixels), focal lengths and principal point (pixels)."""

    width: int = 640
    height: int = 480
    fx: float = 450.0
    fy: float = 450.0
    cx: float = 320.0
    cy: float = 240.0

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 matrix ``K``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class Camera:
    """A depth camera: intrinsics, pose ``T_world_camera`` (4x4, OpenCV frame) and the
    depth range ``[near, far]`` (metres)."""

    intrinsics: Intrinsics
    t_world_camera: np.ndarray
    near: float = 0.01
    far: float = 2.0

    def __post_init__(self) -> None:
        t = np.array(self.t_world_camera, dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError(f"t_world_camera must be 4x4, got {t.shape}")
        if not 0.0 < self.near < self.far:
            raise ValueError(f"need 0 < near < far, got {self.near}, {self.far}")
        t.setflags(write=False)
        object.__setattr__(self, "t_world_camera", t)

    @property
    def position(self) -> np.ndarray:
        """Optical centre in the world frame, ``(3,)`` metres."""
        return self.t_world_camera[:3, 3].copy()

    def view_gl(self) -> np.ndarray:
        """OpenGL view matrix (4x4): world -> GL camera frame (x right, y up, z backward)."""
        return np.diag([1.0, -1.0, -1.0, 1.0]) @ invert(self.t_world_camera)

    def projection_gl(self, sample_offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """OpenGL projection matrix (4x4) of these intrinsics and depth range.

        Maps the image's continuous coordinates ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` (pixel
        centres at integers) onto normalised device coordinates, row 0 at the top.
        ``sample_offset`` ``(du, dv)`` (pixels) is where a rasteriser samples pixel ``(u, v)``
        relative to its centre, ``(u + du, v + dv)``; the matrix is shifted so that those
        samples see the rays of the pixel centres (PyBullet's tiny renderer: ``(-0.5, 0.5)``).
        """
        k = self.intrinsics
        w, h, n, f = k.width, k.height, self.near, self.far
        cx, cy = k.cx + sample_offset[0], k.cy + sample_offset[1]
        return np.array(
            [
                [2.0 * k.fx / w, 0.0, (w - 2.0 * cx - 1.0) / w, 0.0],
                [0.0, 2.0 * k.fy / h, (2.0 * cy + 1.0 - h) / h, 0.0],
                [0.0, 0.0, -(f + n) / (f - n), -2.0 * f * n / (f - n)],
                [0.0, 0.0, -1.0, 0.0],
            ]
        )

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points ``(N, 3)`` -> ``(pixels (N, 2) as (u, v), depth (N,))`` (metres along
        the optical axis; pixels are meaningful where depth > 0)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        t = invert(self.t_world_camera)
        c = p @ t[:3, :3].T + t[:3, 3]
        z = c[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([c[:, 0] / z, c[:, 1] / z], axis=1) * [
                self.intrinsics.fx,
                self.intrinsics.fy,
            ]
        uv += [self.intrinsics.cx, self.intrinsics.cy]
        return uv, z


def look_at(
    eye: Sequence[float] | np.ndarray,
    target: Sequence[float] | np.ndarray,
    up: Sequence[float] | np.ndarray = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """``T_world_camera`` (4x4, OpenCV frame) at ``eye`` looking at ``target``; the image's
    up direction is as close to ``up`` as possible.

    Raises:
        ValueError: ``eye == target`` or the viewing direction is parallel to ``up``.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    forward = target - eye
    if np.linalg.norm(forward) < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return pose(eye, np.stack([right, down, forward], axis=1))


def random_view(
    rng: np.random.Generator,
    *,
    kind: str = "orbitgrasp",
    workspace_size: float = 0.3,
) -> Camera:
    """The protocol's random single view.

    ``kind="orbitgrasp"``: distance ``r ~ U(1.5, 2) * size``, polar angle
    ``theta ~ U(pi/4, pi/2.4)``, azimuth ``phi ~ U(0, pi)`` around the look-at point
    ``(size/2, size/2, 0.15)``, fx = fy = 450. ``kind="edgegrasp"``: ``r ~ U(2, 2.5) * size``,
    ``theta ~ U(pi/4, pi/3)``, look-at height 0.25, fx = fy = 540. 640 x 480, depth 0.01-2 m.
    Draws ``r``, ``theta``, ``phi`` from ``rng`` in that order.
    """
    if kind == "orbitgrasp":
        r_range, theta_range, fx = (1.5, 2.0), (np.pi / 4, np.pi / 2.4), 450.0
    elif kind == "edgegrasp":
        r_range, theta_range, fx = (2.0, 2.5), (np.pi / 4, np.pi / 3), 540.0
    else:
        raise ValueError(f"kind must be 'orbitgrasp' or 'edgegrasp', got {kind!r}")
    r = rng.uniform(*r_range) * workspace_size
    theta = rng.uniform(*theta_range)
    phi = rng.uniform(0.0, np.pi)
    target = np.array([workspace_size / 2, workspace_size / 2, _LOOK_AT[kind]])
    eye = target + r * np.array(
        [np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)]
    )
    return Camera(Intrinsics(fx=fx, fy=fx), look_at(eye, target))


def multi_view(intrinsics: Intrinsics = Intrinsics()) -> list[Camera]:
    """The protocol's three fixed cameras (front, left, right), fx = 450."""
    return [
        Camera(intrinsics, pose(p, Rotation.from_euler("xyz", e).as_matrix()))
        for p, e in zip(MULTI_VIEW_POSITIONS, MULTI_VIEW_EULER_XYZ)
    ]


@dataclass
class DepthImage:
    """One rendered view.

    Attributes:
        depth: ``(H, W)`` float32, metres along the optical axis; 0 where nothing was hit
            or beyond ``camera.far``.
        segmentation: ``(H, W)`` int32 body ids, -1 where nothing was hit.
        camera: the camera that took it.
    """

    depth: np.ndarray
    segmentation: np.ndarray
    camera: Camera


# Where each renderer samples pixel (u, v), relative to its centre (pixels); measured by
# rendering a tilted plane: the EGL / OpenGL renderer samples the centre, the tiny renderer
# a corner.
_TINY_RENDERER_SAMPLE_OFFSET = (-0.5, 0.5)


def render(world: World, camera: Camera) -> DepthImage:
    """Render ``camera``'s depth and segmentation images of ``world``.

    Depth is exact up to the renderer's z-buffer precision: the EGL renderer's depth is
    quantised to steps of about 1e-5 in the z-buffer (0.2 mm standard deviation at 0.6 m),
    the tiny renderer's is within a few micrometres.
    """
    k = camera.intrinsics
    tiny = not (world.egl or world.gui)  # the renderer World.render picks
    projection = camera.projection_gl(_TINY_RENDERER_SAMPLE_OFFSET if tiny else (0.0, 0.0))
    z_buffer, seg = world.render(k.width, k.height, camera.view_gl(), projection)
    n, f = camera.near, camera.far
    zb = z_buffer.astype(np.float64)
    depth = f * n / (f - (f - n) * zb)
    seg = np.where(seg >= 0, seg & ((1 << 24) - 1), -1).astype(np.int32)  # drop link bits
    invalid = (seg < 0) | (zb >= 1.0) | ~np.isfinite(depth)
    depth[invalid] = 0.0
    seg[invalid] = -1
    return DepthImage(depth.astype(np.float32), seg, camera)


def depth_to_points(image: DepthImage) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Back-project the valid pixels (depth > 0).

    Returns:
        ``points`` ``(N, 3)`` float64 world frame (metres), ``pixel_index`` ``(N,)`` int64
        flat indices ``v * W + u``, ``body`` ``(N,)`` int32 segmentation ids.
    """
    k = image.camera.intrinsics
    d = image.depth.astype(np.float64).reshape(-1)
    index = np.flatnonzero(d > 0.0)
    v, u = np.divmod(index, k.width)
    z = d[index]
    cam = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)
    t = image.camera.t_world_camera
    points = cam @ t[:3, :3].T + t[:3, 3]
    return points, index.astype(np.int64), image.segmentation.reshape(-1)[index].astype(np.int32)


@dataclass
class Observation:
    """A fused point cloud of one or more views.

    Attributes:
        points: ``(N, 3)`` float32 world frame (metres), noise included.
        bodies: ``(N,)`` int32 body id each point was rendered from.
        view_index: ``(N,)`` int32 index into ``cameras`` of each point's view.
        camera_positions: ``(V, 3)`` float64 optical centres (world, metres).
        cameras: the ``V`` cameras.
    """

    points: np.ndarray
    bodies: np.ndarray
    view_index: np.ndarray
    camera_positions: np.ndarray
    cameras: list[Camera] = field(default_factory=list)

    @property
    def point_camera_positions(self) -> np.ndarray:
        """``(N, 3)``: the optical centre of each point's view (to orient normals)."""
        return self.camera_positions[self.view_index]


def camera_list(
    cameras: Camera | Sequence[Camera], noise_std: float, rng: np.random.Generator | None, what: str
) -> list[Camera]:
    """The cameras of an observation as a list, after checking its noise settings.

    Raises:
        ValueError: ``noise_std < 0``, or ``noise_std > 0`` without ``rng``.
    """
    if noise_std < 0.0:
        raise ValueError(f"noise_std must be >= 0, got {noise_std}")
    if noise_std > 0.0 and rng is None:
        raise ValueError(f"{what}: noise_std > 0 needs an rng")
    return [cameras] if isinstance(cameras, Camera) else list(cameras)


def observe(
    world: World,
    cameras: Camera | Sequence[Camera],
    *,
    noise_std: float = 0.0005,
    rng: np.random.Generator | None = None,
) -> Observation:
    """Render every camera, back-project, add isotropic Gaussian noise of ``noise_std``
    (metres, per coordinate; 0.5 mm test, 0.8 mm training data) and concatenate the views.

    Raises:
        ValueError: ``noise_std < 0``, or ``noise_std > 0`` without ``rng``.
    """
    cams = camera_list(cameras, noise_std, rng, "observe")
    points, bodies, views = [], [], []
    for i, cam in enumerate(cams):
        p, _, b = depth_to_points(render(world, cam))
        points.append(p)
        bodies.append(b)
        views.append(np.full(len(p), i, dtype=np.int32))
    pts = np.concatenate(points) if points else np.zeros((0, 3))
    if noise_std > 0.0 and len(pts):
        pts = pts + rng.normal(0.0, noise_std, size=pts.shape)
    return Observation(
        points=pts.astype(np.float32),
        bodies=np.concatenate(bodies).astype(np.int32) if bodies else np.zeros(0, np.int32),
        view_index=np.concatenate(views) if views else np.zeros(0, np.int32),
        camera_positions=np.array([c.position for c in cams]).reshape(-1, 3),
        cameras=cams,
    )

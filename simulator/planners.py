"""Grasp planners: what the clutter-removal benchmark asks for a grasp.

A planner maps one observed cloud (world frame, z-up, metres) to ranked grasps
(:class:`orbitgrasp.model.detection.Grasps`, best first). Three exist:

- :class:`ModelPlanner`: the model in-process, through :meth:`Detector.detect` (the same
  pipeline the service runs), with the benchmark's workspace crop.
- :class:`HttpPlanner`: a running service, through the client SDK
  (:meth:`orbitgrasp_client.OrbitGraspClient.detect`). With the same weights it returns
  the same grasps as :class:`ModelPlanner` (it crops to the workspace before sending,
  since the service takes the cloud as given).
- :class:`~orbitgrasp.simulator.baseline.BaselinePlanner`: a geometric antipodal
  baseline that needs no trained model.

:func:`make_planner` builds one from a short spec (``"model"``, ``"baseline"``, a URL, or
a ``.safetensors`` path).

Cameras: ``camera_position`` is ``(3,)`` for one view, or ``(N, 3)`` (the camera each
point was seen from) for fused views; the pipeline orients every estimated normal
towards its own point's camera. The service's request takes one camera, so
:class:`HttpPlanner` estimates the normals of a multi-view cloud itself
(:func:`service_inputs`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial import cKDTree

from orbitgrasp.model.cloud import (
    NeighbourhoodConfig,
    PreprocessConfig,
    Workspace,
    estimate_normals,
    radius_outlier_mask,
    statistical_outlier_mask,
    validate_points,
)
from orbitgrasp.model.detection import DetectionConfig, Detector, Grasps
from orbitgrasp.model.errors import EmptyCloudError, InvalidInputError
from orbitgrasp.model.grasp import GRIPPERS, GripperSpec
from orbitgrasp.model.limits import (
    MAX_APPROACH_CLEARANCE,
    MAX_NUM_CENTERS,
    MAX_ORBIT_SAMPLES,
    MAX_TOP_K,
    MIN_NUM_CENTERS,
)

from .baseline import BaselineConfig, BaselinePlanner
from .plan_types import NOTHING_TO_PLAN, GraspPlanner, PlanResult, empty_grasps

if TYPE_CHECKING:
    from typing_extensions import Self

# The planner types (plan_types) and BaselinePlanner are also importable from here.
__all__ = [
    "BENCHMARK_WORKSPACE",
    "NOTHING_TO_PLAN",
    "BaselinePlanner",
    "GraspPlanner",
    "HttpPlanner",
    "ModelPlanner",
    "PlanResult",
    "empty_grasps",
    "make_planner",
    "service_inputs",
]

#: The clutter-removal crop every planner applies by default.
BENCHMARK_WORKSPACE = Workspace.benchmark()

log = logging.getLogger(__name__)


def service_inputs(
    points: Any, camera_position: Any, workspace: Workspace | None
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``(points, normals, camera)`` to send to a service for one observed cloud.

    The cloud is cropped to ``workspace`` here (the service takes a cloud as given; the
    crop is the pipeline's first stage, so this equals cropping there). One camera
    (``(3,)``, ``(N, 3)`` with a single distinct row, or ``None``) is sent as it is and the
    service estimates the normals. The request takes only one camera, so with several
    distinct per-point cameras the normals are estimated here, as the pipeline would
    (:class:`PreprocessConfig` defaults, the service's): on the points that survive the
    outlier filters, each oriented towards its own point's camera. Points the filters
    drop get the direction to their camera; the service drops them again (the filters
    look at positions only), so its result equals the in-process pipeline's.

    Raises:
        InvalidInputError, NonFiniteError: bad points or cameras.
        EmptyCloudError: nothing left after the crop or the filters.
    """
    pts = validate_points(points)
    cam = None if camera_position is None else np.asarray(camera_position, dtype=np.float64)
    if cam is not None and cam.shape != (3,):
        if cam.shape != (pts.shape[0], 3):
            raise InvalidInputError(
                f"camera_position must have shape (3,) or ({pts.shape[0]}, 3), got {cam.shape}",
                field="camera_position",
            )
        if (cam == cam[:1]).all():
            cam = cam[0]
    if cam is not None and not np.isfinite(cam).all():
        raise InvalidInputError("camera_position is not finite", field="camera_position")
    if workspace is not None:
        keep = workspace.contains(pts)
        pts = pts[keep]
        if cam is not None and cam.ndim == 2:
            cam = cam[keep]
        if pts.shape[0] == 0:
            raise EmptyCloudError("no points left after crop to workspace", field="points")
    if cam is None or cam.ndim == 1:
        return pts, None, cam
    config = PreprocessConfig()
    keep = np.ones(pts.shape[0], dtype=bool)
    if config.statistical is not None:
        sor = config.statistical
        keep = statistical_outlier_mask(pts, sor.num_neighbors, sor.std_ratio)
    if config.radius is not None and keep.any():
        rows = np.flatnonzero(keep)
        keep[rows] = radius_outlier_mask(pts[rows], config.radius.radius, config.radius.min_points)
    if not keep.any():
        raise EmptyCloudError("no points left after outlier removal", field="points")
    towards = cam - pts.astype(np.float64)
    normals = towards / np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-12)
    est = config.normals
    normals[keep] = estimate_normals(pts[keep], est.radius, est.max_neighbors, cam[keep]).normals
    return pts, normals.astype(np.float32), None


# --------------------------------------------------------------------------- model


class ModelPlanner:
    """The model in this process, through :meth:`Detector.detect`.

    Args:
        detector: the detector to use; default: :func:`orbitgrasp.model.default.load_detector`
            with ``weights`` (default: the bundled model) on ``device``.
        config: detection thresholds (default :class:`DetectionConfig`: quality >= 0.5,
            hands meeting the observed cloud dropped, ranked by quality;
            ``rank_by="height"`` is the reference benchmark policy; the gripper the
            model was trained for, its card's ``gripper``).
            Its ``table_height`` is replaced by the one passed to :meth:`plan`.
        num_centers: k neighbourhood centres.
        device: where a loaded network runs.
        weights: a ``.safetensors`` file to load instead of a bundled model.
        model: the bundled model to load without ``weights`` (default ``"default"``).
        workspace: crop applied by the detector's preprocessing (default: the benchmark
            workspace, :meth:`PreprocessConfig.benchmark`); ``None`` keeps the detector's
            preprocessing as it is.
        precision: the loaded network's per-edge matmuls, as
            :func:`~orbitgrasp.model.default.load_detector`'s (default ``fp32``: the same
            grasps on every machine; ``auto``: bf16 where the CPU has bf16 matmuls).
        neighbourhood: the neighbourhood settings instead of the detector's (centre height,
            ``fewer_centers``); ``num_centers`` still sets k.

    The detector's network is shared, not copied; only its preprocessing settings are
    replaced by the benchmark's crop (and its neighbourhood settings by ``neighbourhood``).
    """

    def __init__(
        self,
        detector: Detector | None = None,
        *,
        config: DetectionConfig | None = None,
        num_centers: int = 10,
        device: str = "cpu",
        weights: str | Path | None = None,
        model: str = "default",
        workspace: Workspace | None = BENCHMARK_WORKSPACE,
        precision: str = "fp32",
        neighbourhood: NeighbourhoodConfig | None = None,
    ) -> None:
        self.card: dict[str, Any] | None = None
        if detector is None:
            from orbitgrasp.model.default import load_detector

            detector, self.card = load_detector(
                None if weights is None else Path(weights), model=model, device=device, precision=precision
            )
        elif weights is not None or model != "default" or precision != "fp32":
            raise ValueError("pass either a detector or weights (or a bundled model, a precision), not both")
        if workspace is not None or neighbourhood is not None:
            detector = Detector(
                detector.network,
                preprocess_config=(detector.preprocess_config if workspace is None
                                   else replace(detector.preprocess_config, workspace=workspace)),
                neighbourhood_config=neighbourhood or detector.neighbourhood_config,
                device=detector.device,
            )
        self.detector = detector
        trained_for = None if self.card is None else self.card.get("gripper")
        # without a config, grasps are decoded for the hand the model was trained for
        self.config = config or DetectionConfig(gripper=GRIPPERS.get(trained_for, DetectionConfig().gripper))
        self.num_centers = num_centers
        self.name = (f"model:{Path(weights).name}" if weights is not None
                     else "model" if model == "default" else f"model:{model}")
        if trained_for is not None and GRIPPERS.get(trained_for) != self.config.gripper:
            log.warning("%s was trained for the %s gripper; its grasps are decoded for another one",
                        self.name, trained_for)

    def plan(
        self, points: np.ndarray, camera_position: np.ndarray | None, *, table_height: float
    ) -> PlanResult:
        t0 = time.perf_counter()
        config = replace(self.config, table_height=float(table_height))
        info: dict[str, Any] = {"planner": self.name}
        if self.card is not None:
            info["model"] = {k: self.card.get(k) for k in ("name", "version", "trained", "edge_precision")}
        try:
            detection = self.detector.detect(
                points, camera_position=camera_position, config=config, num_centers=self.num_centers
            )
        except NOTHING_TO_PLAN as e:
            info["error"] = str(e)
            return PlanResult(empty_grasps(), {"total": time.perf_counter() - t0}, info)
        info["preprocess"] = asdict(detection.stats)
        info["cloud_points"] = int(detection.points.shape[0])
        timing = {**detection.timing, "total": time.perf_counter() - t0}
        return PlanResult(detection.grasps, timing, info)


# --------------------------------------------------------------------------- http

class HttpPlanner:
    """A running OrbitGrasp service, through the client SDK.

    Args:
        url: the service root, ``http://host:port``.
        timeout: seconds per request.
        token: bearer token (default ``$ORBITGRASP_TOKEN``).
        config: detection thresholds, as for :class:`ModelPlanner`. The service exposes
            the gripper (a :data:`~orbitgrasp.model.grasp.GRIPPERS` preset),
            ``orbit_samples``, ``min_quality``, ``top_k`` (``None`` is sent as the
            service's maximum, 1000), ``table_height`` and the collision check (off:
            ``collision=None``; on with the default thresholds but for
            ``approach_clearance``, at most 0.3 m); any other field must keep
            its default (``ValueError`` otherwise), except ``rank_by="height"``, which is
            applied here by re-sorting the returned grasps by TCP height (the service
            suppressed near-duplicates in quality order, so the set can differ slightly
            from :class:`ModelPlanner`'s).
        num_centers: k neighbourhood centres.
        workspace: the crop, applied here before sending (the service takes the cloud
            as given); ``None`` sends the cloud uncropped.
        return_point_quality: also ask for the preprocessed cloud and the best quality
            per point (``info["cloud"]`` ``(M, 3)``, ``info["point_quality"]`` ``(M,)``);
            the grasps' ``scene_index`` is then filled (else it is -1).
        client: an existing :class:`orbitgrasp_client.OrbitGraspClient` (tests).
        wire_format: the request body, ``"binary"`` (default: the cloud as raw float32,
            the options in the query) or ``"json"``. The cloud is float32 either way, so
            both give the same grasps.
    """

    def __init__(
        self,
        url: str,
        *,
        timeout: float = 120.0,
        token: str | None = None,
        config: DetectionConfig | None = None,
        num_centers: int = 10,
        workspace: Workspace | None = BENCHMARK_WORKSPACE,
        return_point_quality: bool = False,
        client: Any = None,
        wire_format: str = "binary",
    ) -> None:
        from orbitgrasp_client import OrbitGraspClient

        self.config = config or DetectionConfig()
        default = DetectionConfig()
        unsupported = [
            name
            for name in ("min_angle_to_up_deg", "max_approach_angle_deg", "nms_translation",
                         "nms_rotation_deg", "table_normals", "rim_normals")
            if getattr(self.config, name) != getattr(default, name)
        ]
        collision = self.config.collision
        if collision is not None and default.collision is not None:
            # the service takes the sweep; every other threshold must be the default
            same_sweep = replace(collision, approach_clearance=default.collision.approach_clearance)
            if same_sweep != default.collision:
                unsupported.append("collision thresholds other than approach_clearance")
        self._gripper = _gripper_option(self.config.gripper)
        if self._gripper is None:
            unsupported.append("a gripper other than its presets")
        if unsupported:
            raise ValueError(f"the service does not expose {', '.join(unsupported)}")
        if not MIN_NUM_CENTERS <= num_centers <= MAX_NUM_CENTERS:
            raise ValueError(
                f"num_centers must lie in [{MIN_NUM_CENTERS}, {MAX_NUM_CENTERS}], got {num_centers}"
            )
        if self.config.orbit_samples > MAX_ORBIT_SAMPLES:
            raise ValueError(f"orbit_samples must be <= {MAX_ORBIT_SAMPLES} for the service")
        if self.config.top_k is not None and self.config.top_k > MAX_TOP_K:
            raise ValueError(f"top_k must be <= {MAX_TOP_K} for the service")
        if collision is not None and collision.approach_clearance > MAX_APPROACH_CLEARANCE:
            raise ValueError(f"approach_clearance must be <= {MAX_APPROACH_CLEARANCE} m for the service")
        self.url = url
        self.num_centers = num_centers
        self.workspace = workspace
        self.return_point_quality = return_point_quality
        self.wire_format = wire_format
        self.client = client or OrbitGraspClient(
            base_url=url, token=token, timeout=timeout, wire_format=wire_format
        )
        self.name = url

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def plan(
        self, points: np.ndarray, camera_position: np.ndarray | None, *, table_height: float
    ) -> PlanResult:
        from orbitgrasp_client import APIStatusError

        t0 = time.perf_counter()
        info: dict[str, Any] = {"planner": self.name}
        try:
            pts, normals, cam = service_inputs(points, camera_position, self.workspace)
        except NOTHING_TO_PLAN as e:
            info["error"] = str(e)
            return PlanResult(empty_grasps(), {"total": time.perf_counter() - t0}, info)
        t1 = time.perf_counter()
        collision = self.config.collision
        try:
            response = self.client.detect(
                pts,
                normals=normals,
                camera_position=cam,
                num_centers=self.num_centers,
                orbit_samples=self.config.orbit_samples,
                min_quality=self.config.min_quality,
                top_k=self.config.top_k or MAX_TOP_K,
                table_height=float(table_height),
                collision_check=self.config.collision is not None,
                approach_clearance=None if collision is None else collision.approach_clearance,
                gripper=self._gripper,
                return_point_quality=self.return_point_quality,
                wire_format=self.wire_format,
            )
        except APIStatusError as e:
            # The cloud was validated here, so a 422 means nothing could be planned on it
            # (e.g. too few points above the table); anything else is a real failure.
            if e.status_code != 422:
                raise
            info["error"] = e.detail
            return PlanResult(empty_grasps(), {"total": time.perf_counter() - t0}, info)
        t2 = time.perf_counter()
        grasps = _response_to_grasps(response)
        cloud = response.cloud_points_array()
        if cloud is not None:
            info["cloud_points"] = len(cloud)
            info["cloud"] = cloud
            info["point_quality"] = response.point_quality_array()
            grasps.scene_index = _match_rows(grasps.contacts, cloud)
        if self.config.rank_by == "height" and len(grasps):
            grasps = grasps.take(np.argsort(-grasps.positions[:, 2], kind="stable"))
        info["model"] = dict(response.model)
        timing = {**response.timing, "request": t2 - t1, "total": time.perf_counter() - t0}
        return PlanResult(grasps, timing, info)


def _gripper_option(gripper: GripperSpec) -> dict[str, str] | None:
    """The request's ``gripper`` for a preset, always named (the service's default is its
    model's gripper, which need not be this one); ``None``: no preset is ``gripper``."""
    names = [name for name, spec in GRIPPERS.items() if spec == gripper]
    return {"preset": names[0]} if names else None


def _response_to_grasps(response: Any) -> Grasps:
    if not response.grasps:
        return empty_grasps()
    poses = response.pose_matrices()
    g = response.grasps
    return Grasps(
        positions=np.asarray([x.position for x in g], dtype=np.float64),
        rotations=poses[:, :3, :3].copy(),
        widths=np.asarray([x.width for x in g], dtype=np.float64),
        qualities=response.qualities(),
        contacts=np.asarray([x.contact for x in g], dtype=np.float64),
        normals=np.asarray([x.normal for x in g], dtype=np.float64),
        scene_index=np.full(len(g), -1, dtype=np.int64),
    )


def _match_rows(contacts: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """Row of ``cloud`` nearest to each contact (contacts are cloud points)."""
    if len(contacts) == 0 or len(cloud) == 0:
        return np.full(len(contacts), -1, dtype=np.int64)
    return cKDTree(cloud).query(contacts)[1].astype(np.int64)


# --------------------------------------------------------------------------- factory


def make_planner(spec: str, *, gripper: GripperSpec | None = None, **kwargs: Any) -> GraspPlanner:
    """A planner from a spec string; ``kwargs`` go to its constructor.

    - ``"model"``: :class:`ModelPlanner` with the bundled default weights, ``"model:NAME"``
      with the bundled model ``NAME`` (:data:`~orbitgrasp.model.default.BUNDLED_MODELS`);
    - ``"baseline"``: :class:`~orbitgrasp.simulator.baseline.BaselinePlanner`;
    - ``"http://..."`` or ``"https://..."``: :class:`HttpPlanner` for that service;
    - a path ending in ``.safetensors``: :class:`ModelPlanner` with those weights
      (``FileNotFoundError`` if it does not exist).

    ``gripper``: the hand the grasps are for, put into the planner's ``config``
    (``ValueError`` if a given ``config`` names another non-default gripper).
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"planner spec must be a non-empty string, got {spec!r}")
    s = spec.strip()
    low = s.lower()
    if gripper is not None:
        default = BaselineConfig() if low == "baseline" else DetectionConfig()
        config = kwargs.get("config") or default
        if config.gripper not in (default.gripper, gripper):
            raise ValueError("the planner's config names another gripper than the one given")
        kwargs["config"] = replace(config, gripper=gripper)
    if low == "model":
        return ModelPlanner(**kwargs)
    if low.startswith("model:"):
        return ModelPlanner(model=s.split(":", 1)[1], **kwargs)
    if low == "baseline":
        return BaselinePlanner(**kwargs)
    if low.startswith(("http://", "https://")):
        return HttpPlanner(s, **kwargs)
    if low.endswith(".safetensors"):
        path = Path(s).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"model weights not found: {path}")
        return ModelPlanner(weights=path, **kwargs)
    raise ValueError(
        f"unknown planner {spec!r}: expected 'model', 'model:NAME', 'baseline', an http(s):// URL "
        "or a path to a .safetensors file"
    )

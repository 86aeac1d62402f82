"""Request and response bodies of the API (kept apart from the model's internal types).

Units are metres and degrees; frames are z-up (robot base or world). Static limits are
written here (and so in ``openapi.json``); limits that depend on the settings (the point
count, the body size) are checked by the routes and named in their error messages.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from orbitgrasp.model.collision import CollisionConfig
from orbitgrasp.model.grasp import GRIPPERS
from orbitgrasp.model.limits import (
    MAX_APPROACH_CLEARANCE,
    MAX_NUM_CENTERS,
    MAX_ORBIT_SAMPLES,
    MAX_TARGET_INDICES,
    MAX_TOP_K,
    MIN_NUM_CENTERS,
    MIN_ORBIT_SAMPLES,
    MIN_TOP_K,
)

__all__ = [
    "Box",
    "ErrorItem",
    "ErrorResponse",
    "Float32Array",
    "FunnelOut",
    "GraspOptions",
    "GraspOut",
    "GraspRequest",
    "GraspResponse",
    "GripperOptions",
    "ModelRef",
    "NmsOptions",
    "ServerTiming",
    "TableOut",
    "TargetOptions",
    "Timing",
]

Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
Length = Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)]
#: The names of :data:`orbitgrasp.model.grasp.GRIPPERS`, in its order.
GRIPPER_PRESETS = tuple(GRIPPERS)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Box(_Strict):
    """An axis-aligned box, world frame, bounds inclusive."""

    lower: Vec3 = Field(..., description="(x, y, z) minimum corner, metres")
    upper: Vec3 = Field(..., description="(x, y, z) maximum corner, metres; >= lower")

    @model_validator(mode="after")
    def _ordered(self) -> Box:
        if any(lo > up for lo, up in zip(self.lower, self.upper)):
            raise ValueError(f"lower {self.lower} exceeds upper {self.upper}")
        return self


class NmsOptions(_Strict):
    """Non-maximum suppression: a grasp closer than both thresholds to a better one is dropped."""

    translation: float = Field(0.01, ge=0.0, le=1.0, allow_inf_nan=False, description="metres; 0 disables NMS")
    rotation_deg: float = Field(30.0, ge=0.0, le=180.0, allow_inf_nan=False, description="degrees")


class TargetOptions(_Strict):
    """Grasps on one object only, through one neighbourhood centred on it (object-centric k = 1).

    Exactly one of ``box`` and ``indices``.
    """

    box: Box | None = Field(None, description="the object's bounding box")
    indices: list[Annotated[int, Field(ge=0, lt=2**31)]] | None = Field(
        None,
        min_length=1,
        max_length=MAX_TARGET_INDICES,
        description="rows of `points` that belong to the object (e.g. a segmentation mask)",
    )

    @model_validator(mode="after")
    def _one_of(self) -> TargetOptions:
        if (self.box is None) == (self.indices is None):
            raise ValueError("give exactly one of box and indices")
        return self


class GripperOptions(_Strict):
    """Parallel-jaw gripper geometry, metres: a named preset (default: the model's), each field
    given overriding the preset's value (the figures in brackets are the Panda's)."""

    preset: Literal[GRIPPER_PRESETS] | None = Field(  # type: ignore[valid-type]
        None,
        description="named gripper: 'panda' (Franka Panda hand) or 'robotiq_2f85' "
        "(Robotiq 2F-85: 85 mm stroke, TCP 0.15 m from the flange)",
    )
    max_opening: Length | None = Field(None, description="distance between the open finger pads (0.08)")
    finger_depth: Length | None = Field(None, description="pad length along the approach (0.05)")
    contact_clearance: Annotated[float, Field(ge=0.0, le=0.5, allow_inf_nan=False)] | None = Field(
        None, description="gap between contact and near finger when open (0.008); < max_opening / 2"
    )
    finger_box: tuple[Length, Length, Length] | None = Field(
        None, description="(x, y, z) extents of each finger's collision box (0.018, 0.009, 0.09)"
    )
    tip_ahead_of_tcp: Annotated[float, Field(ge=-0.5, le=0.5, allow_inf_nan=False)] | None = Field(
        None, description="fingertips ahead of the TCP along the approach (0.0097)"
    )
    tcp_to_hand_origin: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] | None = Field(
        None, description="flange to TCP along the approach (0.1025)"
    )
    palm_size: tuple[Length, Length, Length] | None = Field(
        None, description="(x, y, z) extents of the hand body for the collision check (0.063, 0.201, 0.066)"
    )


class GraspOptions(_Strict):
    """Detection options; with a binary body they are query parameters (see the route)."""

    camera_position: Vec3 | None = Field(None, description="orients estimated normals towards the camera")
    workspace: Box | None = Field(None, description="crop the cloud to this box first")
    num_centers: int = Field(10, ge=MIN_NUM_CENTERS, le=MAX_NUM_CENTERS, description="k neighbourhood centres")
    orbit_samples: int = Field(
        36, ge=MIN_ORBIT_SAMPLES, le=MAX_ORBIT_SAMPLES, description="approach directions per point"
    )
    min_quality: float = Field(0.5, ge=0.0, le=1.0, allow_inf_nan=False, description="drop grasps below this probability")
    top_k: int = Field(20, ge=MIN_TOP_K, le=MAX_TOP_K, description="return at most this many grasps")
    nms: NmsOptions = Field(default_factory=NmsOptions)
    max_approach_angle_deg: float | None = Field(
        None, gt=0.0, le=180.0, allow_inf_nan=False, description="drop approaches farther than this from straight down"
    )
    table_height: Finite | None = Field(
        None, description="z of the table plane, metres; absent: fitted to the cloud (else the lowest point)"
    )
    table_collision: bool = Field(
        True,
        description="treat the table (given or fitted) as an obstacle: back grasps off until the finger boxes "
        "clear it and, with collision_check, drop grasps whose swept hand reaches below it",
    )
    collision_check: bool = Field(
        True,
        description="drop grasps whose hand, swept over the approach, meets the observed cloud or the table",
    )
    approach_clearance: float = Field(
        CollisionConfig().approach_clearance,
        ge=0.0,
        le=MAX_APPROACH_CLEARANCE,
        allow_inf_nan=False,
        description="metres of approach, from the pre-grasp to the grasp, swept by the collision check "
        "(0: the grasp pose only); only used when collision_check is true",
    )
    target: TargetOptions | None = Field(None, description="grasps on this object only (k = 1)")
    gripper: GripperOptions | None = Field(
        None, description="gripper geometry: a preset and per-field overrides (default: the gripper the "
        "model was trained for, GET /v1/model 'gripper'; the bundled model's is the Franka Panda)"
    )
    return_coefficients: bool = Field(False, description="include per-point SH coefficients")
    return_point_quality: bool = Field(False, description="include the best quality per point")
    array_format: Literal["list", "base64"] = Field(
        "list", description="per-point arrays as nested lists, or as base64 little-endian float32 (Float32Array)"
    )


class GraspRequest(GraspOptions):
    """``POST /v1/grasps`` with a JSON body: a point cloud in a z-up frame, metres."""

    points: list[Vec3] = Field(..., description="N x 3 points, metres, z up", min_length=1)
    normals: list[Vec3] | None = Field(None, description="N x 3 outward normals; estimated when absent")


# --------------------------------------------------------------------------- responses


class Float32Array(BaseModel):
    """A float32 array: ``np.frombuffer(base64.b64decode(data), '<f4').reshape(shape)``.

    Row-major (C order), little-endian IEEE 754 float32; NaN marks a missing value.
    """

    dtype: Literal["<f4"] = "<f4"
    shape: list[int]
    data: str = Field(..., description="base64 (RFC 4648, with padding) of the raw bytes")


class GraspOut(BaseModel):
    """One grasp; hand frame: z = approach, y = closing direction, x = y cross z."""

    pose: list[list[float]] = Field(..., description="4 x 4 T_world_grasp, row-major")
    position: tuple[float, float, float] = Field(..., description="tool centre point, metres")
    quaternion_xyzw: tuple[float, float, float, float]
    width: float = Field(..., description="opening to pre-shape the hand to (the gripper's maximum), metres")
    object_width: float | None = Field(
        None,
        description="extent along the closing axis of the observed points between the open finger pads, metres "
        "(a lower bound where one side of the object is seen); null when no point lies there",
    )
    quality: float = Field(..., description="predicted success probability")
    contact: tuple[float, float, float] = Field(..., description="the point the near finger rests by")
    normal: tuple[float, float, float] = Field(..., description="outward surface normal there (= hand y)")


class Timing(BaseModel):
    """Seconds per pipeline stage."""

    preprocess: float = Field(..., description="preprocessing, table, neighbourhoods")
    inference: float = Field(..., description="the network forward pass this request was part of")
    postprocess: float = Field(..., description="orbit, filters, selection")


class ServerTiming(BaseModel):
    """Seconds around the pipeline, and the batch this request was merged into."""

    parse: float = Field(..., description="reading and decoding the request")
    queue: float = Field(..., description="waiting for a worker thread and for the network")
    total: float = Field(..., description="from the first byte read to the response built")
    batch_requests: int = Field(..., description="requests merged into the network forward")
    batch_neighbourhoods: int = Field(..., description="neighbourhoods in that forward")


class ModelRef(BaseModel):
    model_config = ConfigDict(protected_namespaces=())

    name: str
    version: str
    trained: bool


class FunnelOut(BaseModel):
    """How much survived each stage: orbit orientations up to ``collision``, then grasps.

    The first zero names the stage that left the answer empty.
    """

    input_points: int = Field(..., description="points received")
    points: int = Field(..., description="points after preprocessing (workspace crop, outliers, voxel grid)")
    candidates: int = Field(..., description="orbit orientations of the points predicted for")
    approach: int = Field(..., description="... whose approach is not upwards and within max_approach_angle_deg")
    table: int = Field(..., description="... whose fingers clear the table (given or fitted)")
    target: int = Field(..., description="... on the target (all of them without a target)")
    quality: int = Field(..., description="... predicted at or above min_quality")
    collision: int = Field(..., description="... whose swept hand meets neither the cloud nor the table")
    grasps: int = Field(..., description="points left with a grasp (their best remaining orientation)")
    nms: int = Field(..., description="grasps left after non-maximum suppression")
    returned: int = Field(..., description="grasps returned (top_k)")


class TableOut(BaseModel):
    height: float = Field(..., description="z of the table plane used, metres")
    source: Literal["given", "fit", "lowest"] = Field(
        ..., description="given in the request, fitted to the cloud, or the lowest point (no table found)"
    )


class GraspResponse(BaseModel):
    model_config = ConfigDict(protected_namespaces=())

    grasps: list[GraspOut] = Field(..., description="best first")
    cloud_points: list[tuple[float, float, float]] | Float32Array | None = Field(
        None, description="the preprocessed cloud (M x 3) that coefficients and point_quality refer to"
    )
    coefficients: list[list[float] | None] | Float32Array | None = Field(
        None, description="per preprocessed point (L+1)^2 SH coefficients (null / NaN where not predicted)"
    )
    point_quality: list[float | None] | Float32Array | None = Field(
        None, description="per preprocessed point the best quality over its orbit (null / NaN: not predicted)"
    )
    table: TableOut
    funnel: FunnelOut = Field(..., description="counts after each stage; says why an answer is empty")
    timing: Timing
    server_timing: ServerTiming
    model: ModelRef
    request_id: str


class ErrorItem(BaseModel):
    field: str | None = Field(None, description="the offending field or parameter, dotted")
    message: str


class ErrorResponse(BaseModel):
    detail: str = Field(..., description="what is wrong, naming the field and the limit")
    field: str | None = Field(None, description="the (first) offending field")
    errors: list[ErrorItem] | None = Field(None, description="every problem found (at most 20)")
    request_id: str | None = None

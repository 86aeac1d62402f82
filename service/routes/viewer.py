"""The interactive 3-D viewer at ``/viewer`` (``Settings.viewer``; off by default).

A static page (``service/viewer/``: ``index.html``, ``viewer.js``, ``viewer.css`` and
three.js vendored under ``vendor/``) that loads a cloud (an uploaded ``.npy`` / ``.ply``,
or a simulator scene from ``GET /viewer/api/scene``), sends it to this service's own
``POST /v1/grasps`` and draws the points (point-quality heat map or height), the grasps
as gripper outlines coloured by quality, and a list of the grasps. Nothing is loaded from
anywhere but this server.

Routes (none of them in the OpenAPI document):

- ``GET /viewer/`` and its files.
- ``GET /viewer/api/config``: the gripper dimensions the outlines are drawn with
  (:data:`orbitgrasp.model.grasp.PANDA`) and whether scenes can be built.
- ``GET /viewer/api/scene?scene=pile|packed&seed=N``: a simulator scene of the benchmark
  (built-in objects), observed by one random camera of the protocol: the cloud inside the
  benchmark workspace (float32 base64), the camera position and the table height; 501
  when pybullet is not installed (the ``sim`` extra).
"""

from __future__ import annotations

import importlib.util
import threading
import time
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Query
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

from orbitgrasp.model.grasp import PANDA

from ..core import encode_float32
from ..deps import require_token
from ..errors import ServiceError

__all__ = ["STATIC_DIR", "install", "router"]

#: The page and its vendored libraries.
STATIC_DIR = Path(__file__).resolve().parents[1] / "viewer"
#: Objects per simulated scene (the benchmark's).
SCENE_OBJECTS = 5
#: Largest seed accepted by the scene endpoint.
MAX_SEED = 2**31 - 1

router = APIRouter(prefix="/viewer/api", include_in_schema=False, dependencies=[Depends(require_token)])
_scene_lock = threading.Lock()  # one PyBullet world at a time


def _simulator_available() -> bool:
    return importlib.util.find_spec("pybullet") is not None


@router.get("/config")
def config() -> dict[str, Any]:
    return {
        "gripper": {
            "max_opening": PANDA.max_opening,
            "finger_depth": PANDA.finger_depth,
            "tip_ahead_of_tcp": PANDA.tip_ahead_of_tcp,
            "tcp_to_hand_origin": PANDA.tcp_to_hand_origin,
        },
        "scenes": _simulator_available(),
        "scene_kinds": ["pile", "packed"],
    }


def observe_scene(kind: str, seed: int) -> dict[str, Any]:
    """Build a ``kind`` scene of the built-in objects from ``seed`` and observe it once."""
    from orbitgrasp.model.cloud import Workspace
    from orbitgrasp.simulator.bullet import World
    from orbitgrasp.simulator.camera import observe, random_view
    from orbitgrasp.simulator.objects import resolve
    from orbitgrasp.simulator.scene import TABLE_HEIGHT, Scene

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    workspace = Workspace.benchmark()
    with _scene_lock, World() as world:
        scene = Scene(world)
        scene.setup_table()
        scene.generate(kind, resolve(None, kind, "test"), SCENE_OBJECTS, rng)
        objects = len(scene.object_bodies())
        obs = observe(world, [random_view(rng)], noise_std=0.0005, rng=rng)
    points = obs.points[workspace.contains(obs.points)]
    return {
        "scene": kind,
        "seed": seed,
        "objects": objects,
        "points": encode_float32(points),
        "camera_position": obs.camera_positions[0].tolist(),
        "table_height": TABLE_HEIGHT,
        "workspace": {"lower": list(workspace.lower), "upper": list(workspace.upper)},
        "seconds": time.perf_counter() - t0,
    }


@router.get("/scene")
async def scene(
    kind: Annotated[Literal["pile", "packed"], Query(alias="scene")] = "packed",
    seed: Annotated[int, Query(ge=0, le=MAX_SEED)] = 0,
) -> dict[str, Any]:
    if not _simulator_available():
        raise ServiceError(501, "scenes need the simulator: pip install 'orbitgrasp[sim]' (pybullet)", field="scene")
    return await run_in_threadpool(observe_scene, kind, seed)


def install(app: FastAPI) -> None:
    """Add the viewer's API and mount its page at ``/viewer`` (``/viewer`` redirects to ``/viewer/``)."""
    app.include_router(router)
    app.mount("/viewer", StaticFiles(directory=STATIC_DIR, html=True), name="viewer")

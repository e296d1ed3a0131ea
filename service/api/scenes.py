"""Public scene routes: list, describe, localise a frame."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Query, Request, Response, UploadFile
from fastapi.concurrency import run_in_threadpool

from service.api.deps import ApiKeyAuth, RuntimeDep, SceneId
from service.api.errors import error_responses
from service.decode import MAX_RENDER_SIZE, parse_gravity, parse_prior, render_request
from service.errors import SceneNotFound
from service.schemas import LocalizeResult, SceneInfo, SceneList

router = APIRouter(tags=["scenes"])


@router.get("/scenes", operation_id="list_scenes", response_model=SceneList, summary="list registered scenes",
            responses=error_responses(503))
def list_scenes(runtime: RuntimeDep) -> SceneList:
    return SceneList(scenes=[SceneInfo(**runtime.scene_info(info)) for info in runtime.store.list()])


@router.get("/scenes/{scene_id}", operation_id="get_scene", response_model=SceneInfo, summary="one scene",
            responses=error_responses(404, 422, 503))
def get_scene(scene_id: SceneId, runtime: RuntimeDep) -> SceneInfo:
    info = runtime.store.head(scene_id)
    if info is None:
        raise SceneNotFound(scene_id)
    return SceneInfo(**runtime.scene_info(info))


@router.post("/scenes/{scene_id}/localize", operation_id="localize", response_model=LocalizeResult,
             summary="estimate the camera pose of one RGB-D frame", dependencies=[ApiKeyAuth],
             responses=error_responses(400, 401, 404, 413, 422, 429, 503))
async def localize(
    scene_id: SceneId,
    runtime: RuntimeDep,
    request: Request,
    rgb: Annotated[UploadFile, File(description="PNG or JPEG, 8-bit colour")],
    fx: Annotated[float, Form(description="focal length in rgb pixels")],
    fy: Annotated[float, Form(description="focal length in rgb pixels")],
    cx: Annotated[float, Form(description="principal point, rgb pixels")],
    cy: Annotated[float, Form(description="principal point, rgb pixels")],
    # UploadFile, not UploadFile | None: the schema then says a binary part (an optional one),
    # not "binary or null", which multipart clients and fuzzers read as a text field
    depth: Annotated[UploadFile, File(description="PNG, 16-bit, one channel, 0 = no measurement; registered "
                                                         "to rgb, same field of view, any resolution. Optional: a "
                                                         "frame without it gets no pose from the methods of this "
                                                         "service (failed, reason depth_mostly_missing)")] = None,  # type: ignore[assignment]
    depth_scale: Annotated[float, Form(description="depth units per metre")] = 1000.0,
    method: Annotated[str | None, Form(description="a name from the scene's methods (default: the service's "
                                                   "configured method); another name is 422")] = None,
    prior: Annotated[str | None, Form(description="JSON 4x4 camera-to-world pose the camera is probably near (the "
                                                  "last answer, or odometry): searched first, then the whole scene "
                                                  "unless prior_only")] = None,
    prior_radius_m: Annotated[float | None, Form(description="how far from prior the answer may lie, metres "
                                                             "(default 0.5)")] = None,
    prior_angle_deg: Annotated[float | None, Form(description="how far from prior the answer may turn, degrees "
                                                              "(default 30)")] = None,
    prior_only: Annotated[bool, Form(description="true: answer only near prior (failed, reason not_near_prior, "
                                                 "when nothing fits there)")] = False,
    gravity: Annotated[str | None, Form(description="JSON [x, y, z] in camera coordinates: the direction of gravity "
                                                    "as the device's IMU measures it (any length); only poses that "
                                                    "agree with it within 5 degrees are searched and answered")] = None,
) -> LocalizeResult:
    near = parse_prior(prior, prior_radius_m, prior_angle_deg, prior_only)
    down = parse_gravity(gravity)
    rgb_bytes, depth_bytes = await rgb.read(), None if depth is None else await depth.read()
    result = await runtime.localize(scene_id, rgb_bytes, depth_bytes, fx, fy, cx, cy, depth_scale, method or None,
                                    near, down)
    return LocalizeResult(**result, request_id=request.scope.get("state", {}).get("request_id"))


@router.get("/scenes/{scene_id}/render", operation_id="render", summary="the scene's mesh rendered at a pose",
            responses={200: {"content": {"image/png": {}}, "description": "the mesh in its vertex colours, PNG"},
                       **error_responses(401, 404, 422, 429, 503)},
            response_class=Response, dependencies=[ApiKeyAuth])
async def render(
    scene_id: SceneId,
    runtime: RuntimeDep,
    pose: Annotated[str, Query(description="JSON 4x4 camera-to-world pose (OpenCV camera axes, metres)")],
    fx: Annotated[float, Query(description="focal length, pixels")],
    fy: Annotated[float, Query(description="focal length, pixels")],
    cx: Annotated[float, Query(description="principal point, pixels")],
    cy: Annotated[float, Query(description="principal point, pixels")],
    width: Annotated[int, Query(description=f"pixels, at most {MAX_RENDER_SIZE[0]}")],
    height: Annotated[int, Query(description=f"pixels, at most {MAX_RENDER_SIZE[1]}")],
) -> Response:
    world_from_camera, intr = render_request(pose, fx, fy, cx, cy, width, height)
    png = await runtime.render(scene_id, world_from_camera, intr)
    return Response(png, media_type="image/png")


@router.get("/scenes/{scene_id}/mesh", operation_id="get_mesh", summary="the scene's mesh as binary PLY",
            responses={200: {"content": {"application/octet-stream": {}},
                             "description": "vertices, vertex colours and triangles (binary little-endian PLY)"},
                       **error_responses(401, 404, 422, 503)},
            response_class=Response, dependencies=[ApiKeyAuth])
async def get_mesh(scene_id: SceneId, runtime: RuntimeDep) -> Response:
    return Response(await run_in_threadpool(runtime.mesh_ply, scene_id), media_type="application/octet-stream")

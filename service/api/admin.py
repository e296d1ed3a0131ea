"""Admin routes (bearer token): register, replace and remove scenes; read and cancel jobs."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Path, Response, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from service.api.deps import AdminAuth, RuntimeDep, SceneId
from service.api.errors import error_responses
from service.errors import SceneNotFound
from service.jobs import Upload
from service.schemas import Job, JobAccepted, SceneInfo

JobId = Annotated[str, Path(pattern=r"^[A-Za-z0-9_-]{1,64}$", description="the job_id a registration answered")]

router = APIRouter(prefix="/admin", tags=["admin"], dependencies=[AdminAuth])

# OpenAPI links: what a client (or a stateful fuzzer) can do next with the scene it registered.
SCENE_LINKS = {
    name: {"operationId": op, "parameters": {"scene_id": "$response.body#/scene_id"}}
    for name, op in (("GetScene", "get_scene"), ("Localize", "localize"), ("DeleteScene", "delete_scene"))
}


JOB_LINKS = {name: {"operationId": op, "parameters": {"job_id": "$response.body#/job_id"}}
             for name, op in (("GetJob", "get_job"), ("CancelJob", "cancel_job"))}


@router.put("/scenes/{scene_id}", operation_id="put_scene", response_model=SceneInfo, status_code=201,
            summary="register or replace a scene",
            description="A registration is a job. With wait=true (the default) the answer comes when the scene can "
                        "be localised (201 created, 200 replaced), or 202 with the job when that takes longer than "
                        "the configured wait; with wait=false, 202 with the job at once. Methods that learn per "
                        "scene are added by a `learn` job afterwards (SceneInfo `learning`).",
            responses={200: {"model": SceneInfo, "description": "replaced an existing scene", "links": SCENE_LINKS},
                       201: {"description": "created", "links": SCENE_LINKS},
                       202: {"model": JobAccepted, "description": "queued: poll status_url", "links": JOB_LINKS},
                       **error_responses(400, 401, 409, 413, 422, 429, 503)})
async def put_scene(
    scene_id: SceneId,
    runtime: RuntimeDep,
    response: Response,
    # optional files typed as UploadFile with a None default: the OpenAPI file then says
    # `format: binary` of them, as of any file, and clients (and the fuzzer) send them as files
    mesh: Annotated[UploadFile, File(description="triangle mesh .ply, .obj, .glb or .off in metres; "
                                                 "per-vertex colours (or a texture) are the appearance")] = None,  # type: ignore[assignment]
    semantic_mesh: Annotated[UploadFile, File(description="same vertices in the same order, "
                                                          "vertex colours = semantic class colours")] = None,  # type: ignore[assignment]
    dynamic_classes: Annotated[str | None, Form(description="JSON [[r, g, b], ...] colours of movable classes")] = None,
    model: Annotated[str | None, Form(description="installed model name (default: the generic one)")] = None,
    up: Annotated[str | None, Form(description="JSON [x, y, z] up direction, default [0, 0, 1]")] = None,
    wait: Annotated[bool, Form(description="true: answer when the scene can be localised; false: 202 with the "
                                           "job at once")] = True,
    frames: Annotated[UploadFile, File(description="a .zip or .tar of an RGB-D scan (camera.json, "
                                                   "frame-NNNNNN.color.png|jpg, .depth.png, .pose.txt): with no mesh, "
                                                   "a mesh is fused from it; with one, its frames are real views the "
                                                   "methods may use")] = None,  # type: ignore[assignment]
) -> SceneInfo | JSONResponse:
    upload = Upload(scene_id, await mesh.read() if mesh is not None else None, mesh.filename if mesh else None,
                    await semantic_mesh.read() if semantic_mesh is not None else None,
                    semantic_mesh.filename if semantic_mesh is not None else None, dynamic_classes, model, up,
                    frames=await frames.read() if frames is not None else None)
    status, body = await runtime.register(upload, wait)
    if status == 202:
        return JSONResponse(JobAccepted(**body).model_dump(), status_code=202,
                            headers={"Location": body["status_url"]})
    response.status_code = status
    return SceneInfo(**await run_in_threadpool(runtime.scene_info, body))


@router.delete("/scenes/{scene_id}", operation_id="delete_scene", status_code=204, response_class=Response,
               summary="remove a scene", responses=error_responses(401, 404, 422, 503))
def delete_scene(scene_id: SceneId, runtime: RuntimeDep) -> Response:
    if not runtime.delete(scene_id):
        raise SceneNotFound(scene_id)
    return Response(status_code=204)


@router.get("/jobs/{job_id}", operation_id="get_job", response_model=Job, summary="state of a job",
            responses=error_responses(401, 404, 422, 503))
def get_job(job_id: JobId, runtime: RuntimeDep) -> Job:
    return Job(**runtime.job(job_id))


@router.delete("/jobs/{job_id}", operation_id="cancel_job", status_code=204, response_class=Response,
               summary="cancel a queued or running job; the scene keeps what it had",
               responses=error_responses(401, 404, 409, 422, 503))
def cancel_job(job_id: JobId, runtime: RuntimeDep) -> Response:
    runtime.cancel_job(job_id)
    return Response(status_code=204)

"""Admin routes (bearer token): register, replace and remove scenes."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Response, UploadFile

from service.api.deps import AdminAuth, RuntimeDep, SceneId
from service.api.errors import error_responses
from service.errors import SceneNotFound
from service.schemas import SceneInfo

router = APIRouter(prefix="/admin", tags=["admin"], dependencies=[AdminAuth])

# OpenAPI links: what a client (or a stateful fuzzer) can do next with the scene it registered.
SCENE_LINKS = {
    name: {"operationId": op, "parameters": {"scene_id": "$response.body#/scene_id"}}
    for name, op in (("GetScene", "get_scene"), ("Localize", "localize"), ("DeleteScene", "delete_scene"))
}


@router.put("/scenes/{scene_id}", operation_id="put_scene", response_model=SceneInfo, status_code=201,
            summary="register or replace a scene",
            responses={200: {"model": SceneInfo, "description": "replaced an existing scene", "links": SCENE_LINKS},
                       201: {"description": "created", "links": SCENE_LINKS},
                       **error_responses(400, 401, 409, 413, 422, 429, 503)})
async def put_scene(
    scene_id: SceneId,
    runtime: RuntimeDep,
    response: Response,
    mesh: Annotated[UploadFile, File(description="triangle mesh .ply, .obj, .glb or .off in metres; "
                                                 "per-vertex colours (or a texture) are the appearance")],
    semantic_mesh: Annotated[UploadFile | None, File(description="same vertices in the same order, "
                                                                 "vertex colours = semantic class colours")] = None,
    dynamic_classes: Annotated[str | None, Form(description="JSON [[r, g, b], ...] colours of movable classes")] = None,
    model: Annotated[str | None, Form(description="installed model name (default: the generic one)")] = None,
    up: Annotated[str | None, Form(description="JSON [x, y, z] up direction, default [0, 0, 1]")] = None,
) -> SceneInfo:
    mesh_bytes = await mesh.read()
    semantic_bytes = await semantic_mesh.read() if semantic_mesh is not None else None
    info, replaced = await runtime.register(
        scene_id, mesh_bytes, mesh.filename, semantic_bytes,
        semantic_mesh.filename if semantic_mesh is not None else None, dynamic_classes, model, up)
    response.status_code = 200 if replaced else 201
    return SceneInfo(**info)


@router.delete("/scenes/{scene_id}", operation_id="delete_scene", status_code=204, response_class=Response,
               summary="remove a scene", responses=error_responses(401, 404, 422, 503))
def delete_scene(scene_id: SceneId, runtime: RuntimeDep) -> Response:
    if not runtime.delete(scene_id):
        raise SceneNotFound(scene_id)
    return Response(status_code=204)

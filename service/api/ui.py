"""The web page at /ui, served by the service itself: its HTML and script, the pinned three.js
that `make setup` installs from the npm registry (service/ui/node_modules), and the sample
scene's frames for a visitor without a camera at hand. Everything else the page shows comes
from the public API (scenes, localize, render, mesh) and, with the admin token typed in, the
admin one."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, HTTPException
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse

from service.settings import REPO_ROOT

UI_DIR = Path(__file__).resolve().parent.parent / "ui"
VENDOR_DIR = UI_DIR / "node_modules"
SAMPLE_DIR = REPO_ROOT / "scenes" / "sample"
# the vendored files the page imports (three.js and the two of its add-ons it uses)
VENDOR_FILES = {"three.module.min.js": "three/build/three.module.min.js",
                "OrbitControls.js": "three/examples/jsm/controls/OrbitControls.js",
                "PLYLoader.js": "three/examples/jsm/loaders/PLYLoader.js"}
SampleName = Annotated[str, PathParam(pattern=r"^frame-\d{6}\.(color\.jpg|depth\.png)$")]

router = APIRouter(include_in_schema=False)


@router.get("/ui", response_class=HTMLResponse)
def page() -> HTMLResponse:
    return HTMLResponse((UI_DIR / "index.html").read_text())


@router.get("/ui/static/{name}")
def static(name: Annotated[str, PathParam(pattern=r"^[a-z]+\.(js|css)$")]) -> FileResponse:
    path = UI_DIR / "static" / name
    if not path.is_file():
        raise HTTPException(404, f"no file ui/static/{name}")
    return FileResponse(path, media_type="text/javascript" if name.endswith(".js") else "text/css")


@router.get("/ui/vendor/{name}")
def vendor(name: str) -> FileResponse:
    if name not in VENDOR_FILES or not (VENDOR_DIR / VENDOR_FILES[name]).is_file():
        raise HTTPException(404, f"no file ui/vendor/{name} (make setup installs it from the npm registry)")
    return FileResponse(VENDOR_DIR / VENDOR_FILES[name], media_type="text/javascript")


@router.get("/ui/samples")
def samples() -> JSONResponse:
    """The sample scene's frames: names and the camera they were taken with."""
    meta = json.loads((SAMPLE_DIR / "scene.json").read_text()) if (SAMPLE_DIR / "scene.json").exists() else {}
    names = sorted(p.name.split(".")[0] for p in (SAMPLE_DIR / "frames").glob("frame-*.color.jpg"))
    return JSONResponse({"scene_id": "sample", "intrinsics": meta.get("intrinsics"),
                         "depth_scale": meta.get("depth_scale", 1000), "frames": names})


@router.get("/ui/samples/{name}")
def sample_file(name: SampleName) -> FileResponse:
    path = SAMPLE_DIR / "frames" / name
    if not path.is_file():
        raise HTTPException(404, f"no sample frame {name}")
    return FileResponse(path, media_type="image/jpeg" if name.endswith(".jpg") else "image/png")

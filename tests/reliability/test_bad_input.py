"""Bad input over both endpoints: every variant gets its documented 4xx with a readable
`detail` and no trace, and a failed replacement leaves the old scene exactly as it was
(same SceneInfo and version, the same mesh and method artifacts array for array, still localising).

Decisions where the contract leaves room (shared/API.md says "PNG or JPEG, 8-bit colour"):
- RGBA, grey, grey+alpha, palette, 1-bit and 16-bit colour images are refused with 422 rather
  than converted: dropping alpha or replicating grey would silently feed the network input it
  was never trained on, and a client sending them has a bug worth telling about.
- A depth PNG must be 16-bit single channel; 8-bit, RGB, palette or JPEG depth is 422.
- Depth of another resolution but the same aspect is accepted (resampled); another aspect is 422.
- An all-zero (or all out-of-range) depth is not an error: 200, status 'failed',
  reason 'depth_mostly_missing', nan true, pose null.
- A broken multipart framing may be 400 (documented) or 422; both are in the table as 4xx.

Each kind's tries are tallied (see conftest.Tally) for the note's table.
"""
from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from tests.reliability.badinput import (
    crafted_png,
    flip_png_chunk,
    glb,
    grid_mesh,
    jpeg,
    jpeg_claiming,
    obj_text,
    off_text,
    pil_bytes,
    ply_ascii,
    ply_binary,
    png,
    replace_idat_with_garbage,
    tetra,
)
from tests.reliability.helpers import ADMIN, assert_clean_error, assert_unchanged, register, snapshot

LOCALIZE = "POST /scenes/{id}/localize"
PUT = "PUT /admin/scenes/{id}"


# ---------------------------------------------------------------------- localize cases


def localize_cases(frame) -> dict[str, list[tuple[str, dict]]]:
    """kind -> [(variant name, {"rgb"?: bytes, "depth"?: bytes, "form"?: overrides, "status"?: set})]."""
    color = np.asarray(Image.open(io.BytesIO(frame.color_png)))
    depth = np.asarray(Image.open(io.BytesIO(frame.depth_png)))
    h, w = color.shape[:2]
    cpng, cjpg, dpng = frame.color_png, jpeg(color), frame.depth_png
    img = Image.fromarray(color)
    cases: dict[str, list[tuple[str, dict]]] = {}

    cases["truncated PNG"] = (
        [(f"rgb[:{n}]", {"rgb": cpng[:n]}) for n in (1, 8, 16, 30, 40, len(cpng) // 4, len(cpng) // 2,
                                                      3 * len(cpng) // 4, len(cpng) - 40)]
        + [(f"depth[:{n}]", {"depth": dpng[:n]}) for n in (8, 30, len(dpng) // 3, len(dpng) - 40)])
    cases["truncated JPEG"] = [(f"rgb[:{n}]", {"rgb": cjpg[:n]})
                               for n in (2, 3, 20, 200, len(cjpg) // 4, len(cjpg) // 2, 9 * len(cjpg) // 10)]
    cases["corrupt PNG"] = [
        ("IHDR bytes flipped (bad CRC)", {"rgb": flip_png_chunk(cpng, b"IHDR")}),
        ("IDAT bytes flipped (bad CRC)", {"rgb": flip_png_chunk(cpng, b"IDAT")}),
        ("IDAT not zlib", {"rgb": replace_idat_with_garbage(cpng)}),
        ("depth IDAT not zlib", {"depth": replace_idat_with_garbage(dpng)}),
        ("depth IDAT flipped", {"depth": flip_png_chunk(dpng, b"IDAT")}),
        ("invalid colour type 5", {"rgb": crafted_png(w, h, 8, 5)}),
        ("invalid bit depth 3", {"rgb": crafted_png(w, h, 3, 2)}),
        ("signature then noise", {"rgb": cpng[:8] + bytes(np.random.default_rng(1).integers(0, 256, 400, np.uint8))}),
        ("IHDR CRC zero", {"rgb": crafted_png(w, h, 8, 2, ihdr_crc=0)}),
    ]
    rng = np.random.default_rng(2)
    soi_noise = b"\xff\xd8\xff" + bytes(rng.integers(0, 256, 2000, np.uint8))
    cases["corrupt JPEG"] = [
        ("SOI then noise", {"rgb": soi_noise}),
        ("header zeroed", {"rgb": cjpg[:3] + b"\x00" * 300 + cjpg[303:]}),
        ("SOF removed", {"rgb": cjpg.replace(b"\xff\xc0", b"\xff\xfe", 1)}),
        ("SOI then EOI", {"rgb": b"\xff\xd8\xff\xd9"}),
        ("scan data removed", {"rgb": cjpg[:cjpg.find(b"\xff\xda")] + b"\xff\xd9"}),
        ("SOF claims 0x0", {"rgb": jpeg_claiming(0, 0, cjpg)}),
    ]
    cases["not an image / other format"] = [
        ("text", {"rgb": b"hello, this is not an image"}),
        ("empty rgb", {"rgb": b""}),
        ("empty depth", {"depth": b""}),
        ("GIF", {"rgb": pil_bytes(img.convert("P"), "GIF")}),
        ("BMP", {"rgb": pil_bytes(img, "BMP")}),
        ("TIFF", {"rgb": pil_bytes(img, "TIFF")}),
        ("WebP", {"rgb": pil_bytes(img, "WEBP")}),
        ("PDF magic", {"rgb": b"%PDF-1.4\n" + b"0" * 100}),
        ("depth as TIFF", {"depth": pil_bytes(Image.fromarray(depth), "TIFF")}),
    ]
    cases["colour not 8-bit RGB (RGBA/grey/...)"] = [
        ("RGBA PNG", {"rgb": png(np.dstack([color, np.full((h, w), 255, np.uint8)]))}),
        ("grey PNG", {"rgb": png(color[..., 0].copy())}),
        ("grey+alpha PNG", {"rgb": pil_bytes(img.convert("LA"), "PNG")}),
        ("palette PNG", {"rgb": pil_bytes(img.convert("P"), "PNG")}),
        ("1-bit PNG", {"rgb": pil_bytes(img.convert("1"), "PNG")}),
        ("16-bit grey PNG", {"rgb": png(depth)}),
        ("16-bit RGB header", {"rgb": crafted_png(w, h, 16, 2)}),
        ("grey JPEG", {"rgb": pil_bytes(img.convert("L"), "JPEG")}),
        ("CMYK JPEG", {"rgb": pil_bytes(img.convert("CMYK"), "JPEG")}),
    ]
    cases["depth not 16-bit single channel"] = [
        ("8-bit grey", {"depth": png((depth // 256).astype(np.uint8))}),
        ("RGB", {"depth": cpng}),
        ("RGBA", {"depth": png(np.dstack([color, color[..., :1]]))}),
        ("palette", {"depth": pil_bytes(img.convert("P"), "PNG")}),
        ("1-bit", {"depth": pil_bytes(img.convert("1"), "PNG")}),
        ("JPEG", {"depth": cjpg}),
        ("16-bit RGB header", {"depth": crafted_png(w, h, 16, 2)}),
    ]
    cases["depth/colour aspect differ"] = [
        (f"depth {dw}x{dh}", {"depth": png(np.full((dh, dw), 1500, np.uint16))})
        for dw, dh in ((240, 240), (240, 320), (100, 10), (1, 1), (640, 240), (320, 100))]
    cases["intrinsics zero/NaN/negative/inf"] = [
        (f"{k}={v}", {"form": {k: v}})
        for k, vals in (("fx", ("0", "-1", "-0.0", "nan", "inf", "-inf", "1e400", "NaN")),
                        ("fy", ("0", "-260", "nan", "inf")),
                        ("cx", ("nan", "inf", "-inf")), ("cy", ("nan", "-inf")),
                        ("depth_scale", ("0", "-1000", "nan", "inf")))
        for v in vals] + [(f"{k}={v!r}", {"form": {k: v}}) for k, v in (("fx", "abc"), ("fy", ""), ("cx", "1,5"),
                                                                     ("cy", "0x10"), ("fx", "[1]"))]
    cases["principal point outside image"] = [
        (f"{k}={v}", {"form": {k: v}})
        for k, v in (("cx", "-1"), ("cx", str(w + 1)), ("cx", "1e6"), ("cy", "-0.5"), ("cy", str(h + 1)),
                     ("cy", "1e9"))]
    cases["decompression bomb (header claims 50000x50000)"] = [
        ("rgb PNG 50000x50000", {"rgb": crafted_png(50000, 50000, 8, 2)}),
        ("depth PNG 50000x50000", {"depth": crafted_png(50000, 50000, 16, 0)}),
        ("rgb JPEG 50000x50000", {"rgb": jpeg_claiming(50000, 50000, cjpg)}),
        ("rgb PNG 2^31-1 square", {"rgb": crafted_png(2 ** 31 - 1, 2 ** 31 - 1, 8, 2)}),
        ("rgb PNG 0x0", {"rgb": crafted_png(0, 0, 8, 2)}),
        ("rgb PNG 7000x7000 (over 40 Mpx)", {"rgb": crafted_png(7000, 7000, 8, 2)}),
    ]
    return cases


def _localize(client, frame, spec: dict, scene_id: str = "room"):
    files = frame.files(spec.get("rgb"), spec.get("depth"))
    return client.post(f"/scenes/{scene_id}/localize", files=files, data=frame.form(**spec.get("form", {})))


LOCALIZE_KINDS = ["truncated PNG", "truncated JPEG", "corrupt PNG", "corrupt JPEG", "not an image / other format",
                  "colour not 8-bit RGB (RGBA/grey/...)", "depth not 16-bit single channel",
                  "depth/colour aspect differ", "intrinsics zero/NaN/negative/inf", "principal point outside image",
                  "decompression bomb (header claims 50000x50000)"]


@pytest.fixture(scope="module")
def localize_client(room):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from tests.reliability.helpers import settings

    with TestClient(create_app(settings(), bundles={}), raise_server_exceptions=False) as c:
        assert register(c, room).status_code == 201
        yield c


@pytest.mark.parametrize("kind", LOCALIZE_KINDS)
def test_bad_localize_input_is_422(localize_client, frame, tally, kind):
    c = localize_client
    before = snapshot(c, "room")
    for name, spec in localize_cases(frame)[kind]:
        r = _localize(c, frame, spec)
        tally.add(kind, LOCALIZE, r.status_code)
        assert_clean_error(r, spec.get("status", 422), what=name)
    assert_unchanged(c, "room", before)
    assert _localize(c, frame, {}).status_code == 200


def test_accepted_variants_are_not_refused(localize_client, frame):
    """The guard is not over-eager: JPEG colour, depth of the same aspect at another size,
    part-type headers that lie (text/plain on a PNG) all localise."""
    color = np.asarray(Image.open(io.BytesIO(frame.color_png)))
    depth = np.asarray(Image.open(io.BytesIO(frame.depth_png)))
    for spec in ({"rgb": jpeg(color)}, {"depth": png(depth[::2, ::2].copy())}):
        r = _localize(localize_client, frame, spec)
        assert r.status_code == 200, r.text
    files = {"rgb": ("x.txt", frame.color_png, "text/plain"), "depth": ("d", frame.depth_png, "application/json")}
    assert localize_client.post("/scenes/room/localize", files=files, data=frame.form()).status_code == 200


def test_all_zero_depth_is_200_failed(localize_client, frame, tally):
    h, w = frame.intrinsics.height, frame.intrinsics.width
    for name, d in (("zeros", np.zeros((h, w), np.uint16)), ("65535 everywhere", np.full((h, w), 65535, np.uint16)),
                    ("one valid pixel", np.pad(np.full((1, 1), 1500, np.uint16), ((0, h - 1), (0, w - 1))))):
        r = _localize(localize_client, frame, {"depth": png(d)})
        tally.add("all-zero / out-of-range depth (200 failed)", LOCALIZE, r.status_code)
        assert r.status_code == 200, r.text
        body = r.json()
        assert (body["status"], body["reason"], body["nan"], body["pose"]) == ("failed", "depth_mostly_missing",
                                                                               True, None), (name, body)


def test_real_bomb_under_configured_pixel_limit(make_app, room, frame, tally):
    """A real image over RELOC_MAX_IMAGE_PIXELS (set small here) is refused before decoding."""
    c = make_app(max_image_pixels=20_000)
    assert register(c, room).status_code == 201
    zeros = png(np.zeros((1000, 1000, 3), np.uint8))  # 1 Mpx in about 3 kB
    for spec in ({}, {"rgb": zeros}, {"depth": png(np.zeros((1000, 1000), np.uint16))}):
        r = _localize(c, frame, spec)
        tally.add("decompression bomb (header claims 50000x50000)", LOCALIZE, r.status_code)
        assert_clean_error(r, 422, "allowed")


def test_missing_fields(localize_client, frame, tally):
    c = localize_client
    for missing in ("rgb", "fx", "fy", "cx", "cy"):
        files = {k: v for k, v in frame.files().items() if k != missing}
        data = {k: v for k, v in frame.form().items() if k != missing}
        r = c.post("/scenes/room/localize", files=files, data=data)
        tally.add("missing fields", LOCALIZE, r.status_code)
        assert_clean_error(r, 422, f"'{missing}' is required")
    # depth is optional (a colour-only frame): no pose, not an error
    r = c.post("/scenes/room/localize", files={"rgb": frame.files()["rgb"]}, data=frame.form())
    tally.add("missing fields", LOCALIZE, r.status_code)
    assert r.status_code == 200 and r.json()["status"] == "failed", r.text
    r = c.post("/scenes/room/localize")
    tally.add("missing fields", LOCALIZE, r.status_code)
    assert_clean_error(r, 422, "required")
    r = c.put("/admin/scenes/room", headers=ADMIN, data={"up": "[0, 0, 1]"})  # no mesh
    tally.add("missing fields", PUT, r.status_code)
    assert_clean_error(r, 422, "needs 'mesh', 'frames' or both")
    r = c.put("/admin/scenes/room", headers=ADMIN)
    tally.add("missing fields", PUT, r.status_code)
    assert_clean_error(r, 422, "needs 'mesh', 'frames' or both")
    assert c.get("/scenes/room").json()["version"] == 1


def test_wrong_content_types(localize_client, frame, tally):
    c = localize_client
    form = frame.form()
    tries = [
        ("POST", "/scenes/room/localize", {"json": {"rgb": "aGVsbG8=", **form}}, {422}),
        ("POST", "/scenes/room/localize", {"data": form}, {422}),  # urlencoded, no files
        ("POST", "/scenes/room/localize", {"content": b"rgb=1", "headers": {"Content-Type": "text/plain"}}, {422}),
        ("POST", "/scenes/room/localize", {"content": b"--x\r\n", "headers": {"Content-Type": "multipart/form-data"}},
         {400, 422}),
        ("POST", "/scenes/room/localize", {"content": b"--b\r\nContent-Disposition: form-data; name=\"rgb\"\r\n\r\nxx",
                                           "headers": {"Content-Type": "multipart/form-data; boundary=b"}}, {400, 422}),
        ("POST", "/scenes/room/localize", {"content": frame.color_png, "headers": {"Content-Type": "image/png"}},
         {422}),
        ("POST", "/scenes/room/localize", {"data": {**form, "rgb": "not a file", "depth": "nor this"}}, {422}),
        ("POST", "/scenes/room/localize", {"files": {"rgb": ("a.png", frame.color_png)},
                                           "data": {**form, "depth": "text instead of a file"}}, {422}),
        ("PUT", "/admin/scenes/room", {"json": {"mesh": "ply"}, "headers": ADMIN}, {422}),
        ("PUT", "/admin/scenes/room", {"data": {"mesh": "ply\nformat ascii 1.0\n"}, "headers": ADMIN}, {422}),
        ("PUT", "/admin/scenes/room", {"content": b"ply\n", "headers": {**ADMIN, "Content-Type": "model/ply"}}, {422}),
        ("PUT", "/admin/scenes/room", {"content": b"--zz\r\n\r\n", "headers": {
            **ADMIN, "Content-Type": "multipart/form-data; boundary=zz"}}, {400, 422}),
    ]
    for method, path, kw, statuses in tries:
        r = c.request(method, path, **kw)
        tally.add("wrong content type / framing", LOCALIZE if method == "POST" else PUT, r.status_code)
        assert_clean_error(r, statuses)
    assert c.get("/scenes/room").json()["version"] == 1


# ---------------------------------------------------------------------- registration cases


def registration_cases(room) -> dict[str, list[tuple[str, dict]]]:
    """kind -> [(variant, {"files": {...}, "data": {...}, "settings"?: {...}})]."""
    v, f, c = tetra()
    nan_v = v.copy()
    nan_v[1, 0] = np.nan
    inf_v = v.copy()
    inf_v[2, 2] = np.inf
    big_v = v * 1e9
    bad_f = f.copy()
    bad_f[0, 1] = 99
    neg_f = f.copy()
    neg_f[2, 0] = -1

    def mesh(filename: str, payload: bytes, **extra) -> dict:
        return {"files": {"mesh": (filename, payload, "application/octet-stream")}, **extra}

    def semantic(data: bytes, name: str = "s.ply") -> dict:
        return {"files": {"mesh": ("m.ply", room.mesh_ply), "semantic_mesh": (name, data)},
                "data": {"dynamic_classes": "[[200, 30, 30]]"}}

    rng = np.random.default_rng(3)
    gv, gf, gc = grid_mesh(60)  # 3600 vertices
    cases: dict[str, list[tuple[str, dict]]] = {}
    cases["unreadable mesh"] = [
        ("garbage .ply", mesh("m.ply", b"ply\nthis is not a mesh\n")),
        ("garbage .obj", mesh("m.obj", b"\x00\x01\x02 binary junk" * 20)),
        ("garbage .glb", mesh("m.glb", b"glTF" + bytes(rng.integers(0, 256, 300, np.uint8)))),
        ("garbage .off", mesh("m.off", b"OFF\nnot numbers here\n")),
        ("unknown type, no extension", mesh("mesh", bytes(rng.integers(0, 256, 500, np.uint8)))),
        ("unsupported extension .stl", mesh("m.stl", b"solid x\nendsolid x\n")),
        ("binary OFF", mesh("m.off", b"OFF BINARY\n" + bytes(range(256)))),
        ("truncated binary PLY", mesh("m.ply", ply_binary(v, f, c)[:-20])),
        ("PLY header only", mesh("m.ply", b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nend_header\n")),
        ("truncated OFF", mesh("m.off", off_text(v, f, c)[:-10])),
    ]
    cases["empty mesh"] = [
        ("0 bytes", mesh("m.ply", b"")),
        ("PLY 0 vertices 0 faces", mesh("m.ply", ply_ascii(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))))),
        ("PLY points, no faces", mesh("m.ply", ply_ascii(v, np.zeros((0, 3)), c))),
        ("OBJ vertices only", mesh("m.obj", obj_text(v, np.zeros((0, 3), int), c))),
        ("OFF 0 faces", mesh("m.off", off_text(v, np.zeros((0, 3), int), c))),
        ("OFF 0 vertices", mesh("m.off", b"OFF\n0 0 0\n")),
        ("whitespace", mesh("m.obj", b"   \n\n  ")),
    ]
    cases["NaN/inf vertices"] = [
        ("PLY ascii NaN", mesh("m.ply", ply_ascii(nan_v, f, c))),
        ("PLY binary NaN", mesh("m.ply", ply_binary(nan_v, f, c))),
        ("PLY binary inf", mesh("m.ply", ply_binary(inf_v, f, c))),
        ("OFF nan", mesh("m.off", off_text(nan_v, f, c))),
        ("OFF inf", mesh("m.off", off_text(inf_v, f, c))),
        ("OBJ nan", mesh("m.obj", obj_text(nan_v, f, c))),
        ("coordinates 1e9 m", mesh("m.ply", ply_binary(big_v, f, c))),
    ]
    cases["faces out of range"] = [
        ("OFF index 99", mesh("m.off", off_text(v, bad_f, c))),
        ("OFF index -1", mesh("m.off", off_text(v, neg_f, c))),
        ("PLY ascii index 99", mesh("m.ply", ply_ascii(v, bad_f, c))),
        ("PLY binary index 99", mesh("m.ply", ply_binary(v, bad_f, c))),
        ("PLY binary index -1", mesh("m.ply", ply_binary(v, neg_f, c))),
        ("OBJ index 99", mesh("m.obj", obj_text(v, bad_f, c))),
    ]
    cases["no colours"] = [
        ("PLY ascii", mesh("m.ply", ply_ascii(v, f))),
        ("PLY binary", mesh("m.ply", ply_binary(v, f, None))),
        ("OBJ", mesh("m.obj", obj_text(v, f))),
        ("OFF", mesh("m.off", off_text(v, f))),
        ("GLB", mesh("m.glb", glb(v, f))),
    ]
    limit = {"max_vertices": 2700}  # the good room has 2660
    cases["too many vertices (limit set to 2700 / default 500000)"] = [
        ("PLY 3600 vertices", mesh("m.ply", ply_binary(gv, gf, gc), settings=limit)),
        ("PLY header claims 3000000", mesh("m.ply", ply_ascii(v, f, c, declared_vertices=3_000_000), settings=limit)),
        ("OBJ 3600 vertices", mesh("m.obj", obj_text(gv, gf, gc), settings=limit)),
        ("OFF 3600 vertices", mesh("m.off", off_text(gv, gf, gc), settings=limit)),
        ("GLB 3600 vertices", mesh("m.glb", glb(gv, gf, gc), settings=limit)),
        ("semantic mesh over the limit", {**semantic(ply_binary(gv, gf, gc)), "settings": limit}),
    ]
    cases["semantic mesh vertex count differs"] = [
        ("fewer vertices", semantic(ply_binary(v, f, c))),
        ("one vertex more", semantic(ply_binary(np.r_[room.vertices, room.vertices[:1]], room.faces, np.r_[
            room.semantic, room.semantic[:1]]))),
        ("unreadable semantic", semantic(b"ply\nnot really\n")),
        ("semantic without colours", semantic(ply_binary(room.vertices, room.faces, None))),
    ]
    bad_dyn = ["[[1, 2", "{}", "\"red\"", "null", "[[256, 0, 0]]", "[[-1, 0, 0]]", "[[1, 2]]", "[[1, 2, 3, 4]]",
               "[[1.5, 2, 3]]", "[[true, false, true]]", "[1, 2, 3]", "[[\"1\", \"2\", \"3\"]]", "NaN"]
    cases["invalid dynamic_classes"] = [
        (d, {**semantic(room.semantic_ply), "data": {"dynamic_classes": d}}) for d in bad_dyn]
    bad_up = ["[0, 0, 0]", "[1, 2]", "[1, 2, 3, 4]", "up", "[NaN, 0, 1]", "[1e999, 0, 0]", "{\"x\": 1}",
              "[\"a\", \"b\", \"c\"]", "[true, false, true]", "1", "[[0, 0, 1]]", "[1e-12, 0, 0]"]
    cases["invalid up"] = [(u, mesh("m.ply", room.mesh_ply, data={"up": u})) for u in bad_up]
    # a model name is checked by a deployment that runs a method reading models (the paper method)
    cases["unknown model"] = [(m, mesh("m.ply", room.mesh_ply, data={"model": m}, settings=WITH_MODELS))
                              for m in ("no-such-model", "../models/gatsloc", "GATSLOC-CPU ", "x" * 300)]
    return cases


WITH_MODELS = {"methods": "views,paper"}
REGISTRATION_KINDS = ["unreadable mesh", "empty mesh", "NaN/inf vertices", "faces out of range", "no colours",
                      "too many vertices (limit set to 2700 / default 500000)", "semantic mesh vertex count differs",
                      "invalid dynamic_classes", "invalid up", "unknown model"]


@pytest.fixture(params=["memory", pytest.param("redis", marks=pytest.mark.redis)])
def store_factory(request):
    """() -> a fresh store of the parametrised kind (Redis: a prefix of its own, purged after)."""
    import uuid

    from service.store import MemoryStore
    from service.store.redis import RedisStore

    made = []

    def make():
        if request.param == "memory":
            return MemoryStore()
        store = RedisStore(request.getfixturevalue("private_redis").url, prefix=f"rel-bad-{uuid.uuid4().hex[:8]}:")
        made.append(store)
        return store

    make.kind = request.param
    yield make
    for s in made:
        s.purge()


def _redis_keys(store) -> set[str]:
    return {k.decode() for k in store._r.scan_iter(match=store.prefix + "*")}


@pytest.mark.parametrize("kind", REGISTRATION_KINDS)
def test_bad_registration_is_422_and_leaves_old_scene(make_app, store_factory, room, frame, tally, kind, request):
    apps = {}
    for name, spec in registration_cases(room)[kind]:
        key = tuple(sorted(spec.get("settings", {}).items()))
        if key not in apps:  # one app per settings variant, with the good scene registered
            store = store_factory()
            models = request.getfixturevalue("bundles") if spec.get("settings") == WITH_MODELS else None
            c = make_app(scene_store=store, models=models, **spec.get("settings", {}))
            assert register(c, room).status_code == 201
            apps[key] = (c, snapshot(c, "room"), _redis_keys(store) if store_factory.kind == "redis" else None)
        c, before, keys_before = apps[key]
        r = c.put("/admin/scenes/room", headers=ADMIN, files=spec["files"], data=spec.get("data", {}))
        tally.add(kind, PUT, r.status_code)
        assert_clean_error(r, 422, what=name)
        # the same failure on a new id must not create it either
        r2 = c.put("/admin/scenes/fresh", headers=ADMIN, files=spec["files"], data=spec.get("data", {}))
        tally.add(kind, PUT, r2.status_code)
        assert_clean_error(r2, 422, what=name)
        assert_unchanged(c, "room", before)
        assert c.get("/scenes/fresh").status_code == 404
        assert [s["scene_id"] for s in c.get("/scenes").json()["scenes"]] == ["room"]
        if keys_before is not None:
            leftover = _redis_keys(c.app.state.runtime.store) - keys_before
            assert not leftover, f"{name}: keys left behind {sorted(leftover)[:5]}"
    for c, before, _ in apps.values():
        r = c.post("/scenes/room/localize", files=frame.files(), data=frame.form())
        assert r.status_code == 200 and r.json()["scene_version"] == before[0]["version"] == 1, r.text


def test_a_million_vertices_over_default_limit(make_app, room, tally):
    """A real 1.2 M-vertex binary PLY (about 40 MB with faces) against the default 500000."""
    c = make_app()
    assert register(c, room).status_code == 201
    before = snapshot(c, "room")
    gv, gf, gc = grid_mesh(1100)
    data = ply_binary(gv, gf, gc)
    r = c.put("/admin/scenes/room", headers=ADMIN, files={"mesh": ("big.ply", data)})
    tally.add("too many vertices (limit set to 2700 / default 500000)", PUT, r.status_code)
    assert_clean_error(r, 422, "more than the 500000 allowed")
    assert_unchanged(c, "room", before)


# ---------------------------------------------------------------------- body limits


def test_body_over_limit_is_413(make_app, room, frame, tally):
    c = make_app(max_body_bytes=256 * 1024, max_mesh_body_bytes=512 * 1024)
    assert register(c, room).status_code == 201
    before = snapshot(c, "room")
    big_rgb = frame.color_png + b"\0" * (300 * 1024)
    gv, gf, gc = grid_mesh(200)  # about 1.1 MB
    tries = [
        ("POST", "/scenes/room/localize", {"files": frame.files(big_rgb), "data": frame.form()}),
        ("POST", "/scenes/room/localize", {"content": b"x" * 10, "headers": {
            "Content-Length": str(5 * 2 ** 30), "Content-Type": "multipart/form-data; boundary=b"}}),
        ("PUT", "/admin/scenes/room", {"files": {"mesh": ("m.ply", ply_binary(gv, gf, gc))}, "headers": ADMIN}),
        ("PUT", "/admin/scenes/room", {"content": b"x", "headers": {
            **ADMIN, "Content-Length": str(2 ** 40), "Content-Type": "multipart/form-data; boundary=b"}}),
        ("GET", "/scenes", {"content": b"y" * (300 * 1024)}),
    ]
    for method, path, kw in tries:
        r = c.request(method, path, **kw)
        tally.add("body over the configured limit", LOCALIZE if method == "POST" else PUT if method == "PUT" else
                  "GET /scenes", r.status_code)
        assert_clean_error(r, 413, "larger than")
    assert_unchanged(c, "room", before)


def test_multi_gigabyte_streamed_body_is_refused_early(tally):
    """A 4 GiB body without Content-Length, streamed from a generator (never allocated): the
    live server answers 413 once the limit is crossed, having read little more than the limit."""
    import time

    import httpx

    from service.app import create_app
    from tests.reliability.helpers import live_server, settings

    limit = 1024 * 1024
    app = create_app(settings(max_body_bytes=limit, max_mesh_body_bytes=2 * limit), bundles={})
    sent = {"bytes": 0}
    chunk = b"\0" * 65536

    def body():
        for _ in range(4 * 2 ** 30 // len(chunk)):
            sent["bytes"] += len(chunk)
            yield chunk

    with live_server(app) as url:
        headers = {"Content-Type": "multipart/form-data; boundary=b", **ADMIN}
        for method, path, lim in (("POST", "/scenes/x/localize", limit), ("PUT", "/admin/scenes/x", 2 * limit)):
            sent["bytes"] = 0
            t0 = time.monotonic()
            try:
                r = httpx.request(method, url + path, content=body(), headers=headers, timeout=30)
                status, text = r.status_code, r.text
            except httpx.HTTPError as exc:  # the server may close while we still send: then no answer was read
                status, text = None, repr(exc)
            elapsed = time.monotonic() - t0
            tally.add("multi-GB streamed body", LOCALIZE if method == "POST" else PUT, status or 413)
            assert status == 413, text
            assert "larger than" in text
            # stopped early, not after 4 GiB (what the client wrote past the limit sat in socket buffers)
            assert sent["bytes"] < lim + 64 * 2 ** 20, sent["bytes"]
            assert elapsed < 20
        assert httpx.get(url + "/healthz", timeout=5).status_code == 200

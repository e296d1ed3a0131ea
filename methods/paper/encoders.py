"""ONNX sessions of one model directory: the image encoder, the mesh encoder and the matching
heads. Every shape and the input normalisation are read from the files themselves (the JSON
under the `reloc` key of the ONNX metadata_props), so serving cannot drift from training.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import onnxruntime as ort

from core.geometry import Intrinsics
from methods.paper.preprocess import NetFrame, Normalisation, prepare_frame

MODEL_FILES = ("image_encoder.onnx", "mesh_encoder.onnx", "heads.npz")  # + in_image.onnx (optional)


@dataclass
class ImageEmbedding:
    """Per-level cell embeddings of one frame: levels[l] is (cells_l, dim_l) float32, cells in
    row-major order of LEVEL_SHAPES[l] (flat index row * cols + col)."""

    levels: list[np.ndarray]


@dataclass
class Heads:
    """The single-layer matching heads as numpy arrays.

    conf_w[l]: (dim_l,), conf_b[l]: float (level 0 = in-image classifier);
    offset_w: (2, 2 * dim_6), offset_b: (2,).
    """

    conf_w: list[np.ndarray]
    conf_b: list[float]
    offset_w: np.ndarray
    offset_b: np.ndarray

    @classmethod
    def load(cls, path: str, levels: int) -> Heads:
        with np.load(path) as z:
            conf_w = [z[f"conf{level}_w"].astype(np.float32) for level in range(levels)]
            conf_b = [float(z[f"conf{level}_b"][0]) for level in range(levels)]
            return cls(conf_w, conf_b, z["offset_w"].astype(np.float32), z["offset_b"].astype(np.float32))

    def confidence(self, level: int, f: np.ndarray, e: np.ndarray) -> np.ndarray:
        """(M,) float32 sigmoid(w . |f - e| + b) for (M, dim) cell and vertex embeddings."""
        logit = np.abs(as_float32(f) - as_float32(e)) @ self.conf_w[level] + self.conf_b[level]
        return _sigmoid(logit)

    def offset(self, f: np.ndarray, e: np.ndarray) -> np.ndarray:
        """(M, 2) float32 position in the final cell, each in (0, 1), (x along width, y along height)."""
        d = f.shape[1]
        logit = as_float32(f) @ self.offset_w[:, :d].T + as_float32(e) @ self.offset_w[:, d:].T
        return _sigmoid(logit + self.offset_b)


def as_float32(x: np.ndarray) -> np.ndarray:
    """x as float32, without a copy when it is already. float16 goes through a 65,536-entry
    table: numpy's own cast of float16 runs without SIMD here, and the table gives the same
    bits faster."""
    if x.dtype == np.float16:
        return np.take(_HALF_TO_FLOAT, x.view(np.uint16))
    return x.astype(np.float32, copy=False)


_HALF_TO_FLOAT = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float32)
_HALF_TO_FLOAT.flags.writeable = False


def _sigmoid(x: np.ndarray) -> np.ndarray:
    out: np.ndarray = (1.0 / (1.0 + np.exp(-np.clip(x, -60.0, 60.0)))).astype(np.float32)
    return out


def _session(path: str, threads: int, arena: bool = True) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Idle pool threads that spin keep burning the cores the other workers, RANSAC and the
    # decoder need, and on loaded cores the spinning slows the encoder itself.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    # arena=False: memory is given back after each run (for one-off, mesh-sized inputs).
    so.enable_cpu_mem_arena = arena
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


class ModelBundle:
    """The loaded networks of one model directory. Build with `ModelBundle.load(model_dir)`."""

    def __init__(self, name: str, path: str, meta: dict[str, Any], image: ort.InferenceSession,
                 mesh: ort.InferenceSession, heads: Heads, in_image: ort.InferenceSession | None = None) -> None:
        self.name, self.path, self.meta = name, path, meta
        self._image, self._mesh, self.heads = image, mesh, heads
        self._in_image = in_image
        self.level_shapes: list[tuple[int, int]] = [tuple(s) for s in meta["level_shapes"]]
        self.level_dims: list[int] = list(meta["level_dims"])
        self.input_size: tuple[int, int] = (int(meta["input_height"]), int(meta["input_width"]))
        self.neighbours: int = int(meta["neighbours"])
        self.normalisation = Normalisation.from_dict(meta["normalisation"])
        self._image_outputs = [o.name for o in image.get_outputs()]

    @classmethod
    def load(cls, model_dir: str, threads: int = 2) -> ModelBundle:
        """Open the ONNX sessions of `model_dir` (raises FileNotFoundError / ValueError)."""
        for f in MODEL_FILES:
            if not os.path.isfile(os.path.join(model_dir, f)):
                raise FileNotFoundError(f"model directory {model_dir!r} lacks {f}")
        image = _session(os.path.join(model_dir, "image_encoder.onnx"), threads)
        # a worker runs the mesh encoder once per registration, on mesh-sized inputs: an arena
        # would keep holding that memory after the run (and grow with the next scene)
        mesh = _session(os.path.join(model_dir, "mesh_encoder.onnx"), threads, arena=False)
        meta = _read_meta(image)
        if _read_meta(mesh) != meta:
            raise ValueError(f"{model_dir}: image and mesh encoders come from different models")
        shapes = [tuple(o.shape[1:]) for o in image.get_outputs()]
        for (rows, cols), dim, shape in zip(meta["level_shapes"], meta["level_dims"], shapes, strict=False):
            if shape != (rows * cols, dim):
                raise ValueError(f"{model_dir}: image encoder output {shape} disagrees with its metadata")
        heads = Heads.load(os.path.join(model_dir, "heads.npz"), len(meta["level_dims"]))
        in_image_path = os.path.join(model_dir, "in_image.onnx")
        in_image = _session(in_image_path, threads) if os.path.isfile(in_image_path) else None
        return cls(meta.get("name", os.path.basename(os.path.normpath(model_dir))), model_dir, meta,
                   image, mesh, heads, in_image)

    def in_image_probability(self, e0: np.ndarray, f0: np.ndarray) -> np.ndarray:
        """(N,) float32 level-0 probability: e0 (N, dim_0) vertex embeddings (float16), f0
        (dim_0,) the frame's level-0 embedding."""
        if len(e0) == 0:
            return np.zeros(0, np.float32)
        if self._in_image is not None:
            p0: np.ndarray = self._in_image.run(["p0"], {"e0": np.ascontiguousarray(e0, dtype=np.float16),
                                                         "f0": f0.reshape(1, -1).astype(np.float32)})[0]
            return p0
        return self.heads.confidence(0, f0[None], e0)

    @property
    def level_slices(self) -> list[slice]:
        out, start = [], 0
        for d in self.level_dims:
            out.append(slice(start, start + d))
            start += d
        return out

    def prepare(self, color: np.ndarray, depth: np.ndarray, intr: Intrinsics) -> NetFrame:
        """prepare_frame with this model's input normalisation."""
        return prepare_frame(color, depth, intr, self.normalisation)

    def encode_image(self, frame: NetFrame) -> ImageEmbedding:
        """Cell embeddings of one prepared frame (frame.rgbd (1, 4, H, W) float32)."""
        expected = (1, 4) + self.input_size
        if frame.rgbd.shape != expected:
            raise ValueError(f"rgbd must be {expected}, got {frame.rgbd.shape}")
        outs = self._image.run(self._image_outputs, {"rgbd": frame.rgbd.astype(np.float32, copy=False)})
        return ImageEmbedding([o[0] for o in outs])

    def embed_mesh(self, features: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
        """(N, 768) float16 vertex descriptors of a whole mesh.

        features: (N, 12) float32 from methods.paper.features.vertex_features;
        neighbours: (N, k) int (-1 padded), k = self.neighbours.
        """
        if features.ndim != 2 or features.shape[1] != int(self.meta["num_features"]):
            raise ValueError(f"features must be (N, {self.meta['num_features']}), got {features.shape}")
        if neighbours.shape != (len(features), self.neighbours):
            raise ValueError(f"neighbours must be ({len(features)}, {self.neighbours}), got {neighbours.shape}")
        if len(features) == 0:
            return np.zeros((0, sum(self.level_dims)), np.float16)
        out: np.ndarray = self._mesh.run(["embeddings"], {"features": features.astype(np.float32, copy=False),
                                                          "neighbours": neighbours.astype(np.int64)})[0]
        return out.astype(np.float16)


def _read_meta(session: ort.InferenceSession) -> dict[str, Any]:
    props = session.get_modelmeta().custom_metadata_map
    if "reloc" not in props:
        raise ValueError("ONNX file carries no `reloc` metadata; export it with `reloc export`")
    meta: dict[str, Any] = json.loads(props["reloc"])
    return meta


def available_models(models_root: str = "models") -> dict[str, str]:
    """Installed model directories under models_root: {name: path}."""
    out: dict[str, str] = {}
    if not os.path.isdir(models_root):
        return out
    for entry in sorted(os.listdir(models_root)):
        path = os.path.join(models_root, entry)
        if all(os.path.isfile(os.path.join(path, f)) for f in MODEL_FILES):
            out[entry] = path
    return out

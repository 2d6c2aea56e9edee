"""The `Backbone` protocol, its registry, ONNX backbones (DINOv2) and the DINOv2 export.

A backbone maps crops uint8 (N, S, S, 3) RGB -> float32 (N, D) features. Its preprocessing
(input size S, mean/std for its normalisation, the background fill used by
`perception.preprocess.make_crop`) travels with it in `BackboneConfig`, so crops made for one
backbone cannot silently be fed to another. `identity` is what the inventory records and checks.
"""
from __future__ import annotations

import json
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from perception.checksums import sha256_file
from perception.errors import BackboneError, RegistryError
from perception.onnx_session import open_cpu_session

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
IMAGENET_FILL = (124, 116, 104)  # the ImageNet mean in uint8: normalises to ~0


@dataclass(frozen=True)
class BackboneConfig:
    """input_size: crop side S (px); mean/std: per-channel normalisation of x/255; fill: uint8
    RGB background of the crop; dim: feature dimension D."""

    input_size: int
    dim: int
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    fill: tuple[int, int, int] = IMAGENET_FILL

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


@runtime_checkable
class Backbone(Protocol):
    name: str
    config: BackboneConfig

    def embed(self, crops: np.ndarray) -> np.ndarray:
        """(N, S, S, 3) uint8 RGB crops -> (N, D) float32 features."""
        ...

    @property
    def identity(self) -> dict:
        """{"name", "sha256", "dim", "input_size"}: recorded in and checked against inventories."""
        ...


def check_crops(crops: np.ndarray, config: BackboneConfig) -> np.ndarray:
    c = np.asarray(crops)
    S = config.input_size
    if c.ndim != 4 or c.shape[1:] != (S, S, 3) or c.dtype != np.uint8:
        raise BackboneError(f"crops must be uint8 (N, {S}, {S}, 3), got {c.dtype} {c.shape}; make them with "
                            f"perception.preprocess.make_crops(rgb, masks, {S}, config.fill)")
    return c


def normalise_nchw(crops: np.ndarray, config: BackboneConfig) -> np.ndarray:
    """(N, 3, S, S) float32 ((x / 255) - mean) / std of uint8 (N, S, S, 3) crops."""
    x = crops.astype(np.float32) / 255.0
    x = (x - np.asarray(config.mean, np.float32)) / np.asarray(config.std, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


class OnnxBackbone:
    """Any ONNX image encoder: input [N, 3, S, S] (any name), output [N, D] or [N, T, D] (the
    first token, CLS, is taken). `sha256` (if given) must match the file."""

    def __init__(self, path: str | Path, config: BackboneConfig, name: str, sha256: str | None = None,
                 threads: int | None = None, batch_size: int = 16) -> None:
        self.path = Path(path)
        self.name, self.config, self.batch_size = name, config, batch_size
        if not self.path.is_file():
            raise BackboneError(f"backbone ONNX {self.path} does not exist; export it on a networked machine "
                                "with `caliper-cell export-dinov2 OUT.onnx` (perception.export_dinov2) and copy it here")
        self.sha256 = sha256_file(self.path)
        if sha256 is not None and sha256 != self.sha256:
            raise BackboneError(f"{self.path} has sha256 {self.sha256[:12]}..., expected {sha256[:12]}...: the file "
                                "is not the one recorded (re-export or copy the right file)")
        self.session = open_cpu_session(self.path, BackboneError, "the file is corrupt or truncated, re-export it",
                                        threads)
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        S = config.input_size
        if len(inp.shape) != 4 or any(isinstance(d, int) and d != want for d, want in zip(inp.shape[1:], (3, S, S))):
            raise BackboneError(f"{self.path} takes input {inp.shape}; this backbone needs [N, 3, {S}, {S}]")
        out_dim = self.session.get_outputs()[0].shape[-1]
        if isinstance(out_dim, int) and out_dim != config.dim:
            raise BackboneError(f"{self.path} outputs {out_dim}-d features but {name} is {config.dim}-d; "
                                "pick the matching variant (vitb14: 768, vits14: 384)")

    @property
    def identity(self) -> dict:
        return {"name": self.name, "sha256": self.sha256, "dim": self.config.dim,
                "input_size": self.config.input_size}

    def embed(self, crops: np.ndarray) -> np.ndarray:
        c = check_crops(crops, self.config)
        out = np.empty((len(c), self.config.dim), dtype=np.float32)
        for i in range(0, len(c), self.batch_size):
            y = self.session.run(None, {self.input_name: normalise_nchw(c[i:i + self.batch_size], self.config)})[0]
            if y.ndim == 3:
                y = y[:, 0]
            if y.shape[-1] != self.config.dim:
                raise BackboneError(f"{self.path} produced {y.shape[-1]}-d features, expected {self.config.dim}")
            out[i:i + len(y)] = y
        return out


DINOV2_DIMS = {"vitb14": 768, "vits14": 384}


def dinov2_config(variant: str) -> BackboneConfig:
    if variant not in DINOV2_DIMS:
        raise BackboneError(f"unknown DINOv2 variant {variant!r}; use one of {sorted(DINOV2_DIMS)}")
    return BackboneConfig(input_size=224, dim=DINOV2_DIMS[variant])


class Dinov2OnnxBackbone(OnnxBackbone):
    """DINOv2 ViT-B/14 (768-d) or ViT-S/14 (384-d) CLS features from an exported ONNX file;
    input 224 px, ImageNet mean/std."""

    def __init__(self, path: str | Path, variant: str = "vitb14", sha256: str | None = None,
                 threads: int | None = None) -> None:
        super().__init__(path, dinov2_config(variant), f"dinov2-{variant}", sha256, threads)


def export_onnx_encoder(model, out_path: str | Path, input_size: int, opset: int = 17,
                        atol: float = 1e-4, rtol: float = 1e-3, seed: int = 0) -> str:
    """Export a torch image encoder to ONNX (input `pixel_values` [N, 3, S, S], dynamic N,
    output `features`) and check onnxruntime against torch on a batch of 3 (as timm's
    onnx_export does). Returns the file's sha256; raises BackboneError on a mismatch."""
    import onnxruntime as ort
    import torch

    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    gen = torch.Generator().manual_seed(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter: stable for ViTs
        torch.onnx.export(model, (torch.randn(1, 3, input_size, input_size, generator=gen),), str(out_path),
                          input_names=["pixel_values"], output_names=["features"], opset_version=opset,
                          dynamic_axes={"pixel_values": {0: "batch"}, "features": {0: "batch"}}, dynamo=False)
    x = torch.randn(3, 3, input_size, input_size, generator=gen)
    with torch.no_grad():
        want = model(x).numpy()
    try:
        got = ort.InferenceSession(str(out_path), providers=["CPUExecutionProvider"]).run(
            None, {"pixel_values": x.numpy()})[0]
    except Exception as err:  # onnxruntime's Fail / InvalidArgument
        raise BackboneError(f"exported {out_path} does not run on a batch of 3 ({err}); the model is not "
                            "batch-dynamic (use tensor.shape[0], not len(tensor), in forward)") from err
    if got.shape != want.shape or not np.allclose(got, want, atol=atol, rtol=rtol):
        err = float(np.abs(got - want).max()) if got.shape == want.shape else float("nan")
        raise BackboneError(f"exported {out_path} disagrees with torch (shape {got.shape} vs {want.shape}, "
                            f"max abs diff {err:.2e}); do not use this file")
    return sha256_file(out_path)


def export_dinov2(out_path: str | Path, variant: str = "vitb14", model=None, opset: int = 17) -> dict:
    """Export DINOv2 `variant` CLS features to ONNX (dynamic batch, opset 17, antialias off in the
    positional-embedding interpolation), verify it against torch and write `<out>.json` with its
    sha256. Needs network access for torch hub unless `model` (a torch module) is passed.
    Returns the sidecar dict {"variant", "dim", "sha256", "opset", "input_size"}."""
    cfg = dinov2_config(variant)
    if model is None:
        import torch

        try:
            model = torch.hub.load("facebookresearch/dinov2", f"dinov2_{variant}")
        except Exception as err:
            raise BackboneError(
                f"could not fetch DINOv2 {variant} from torch hub ({type(err).__name__}: {err}). This step needs "
                "internet access: run `caliper-cell export-dinov2 OUT.onnx` on a networked machine, copy OUT.onnx "
                "and OUT.json here and pass the file to enrollment/recognition") from err
    if hasattr(model, "interpolate_antialias"):
        model.interpolate_antialias = False
    sha = export_onnx_encoder(model, out_path, cfg.input_size, opset)
    meta = {"variant": variant, "dim": cfg.dim, "sha256": sha, "opset": opset, "input_size": cfg.input_size}
    Path(out_path).with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    return meta


# ---------------------------------------------------------------- registry
@dataclass(frozen=True)
class BackboneSpec:
    """A registered backbone: its factory and its preprocessing config (known before building)."""

    name: str
    factory: Callable[..., Backbone]
    config: BackboneConfig
    needs_file: bool


_REGISTRY: dict[str, BackboneSpec] = {}


def register_backbone(name: str, config: BackboneConfig, needs_file: bool = False):
    def deco(factory: Callable[..., Backbone]) -> Callable[..., Backbone]:
        if name in _REGISTRY and _REGISTRY[name].factory is not factory:
            raise RegistryError(f"backbone name {name!r} is already registered; pick another name")
        _REGISTRY[name] = BackboneSpec(name, factory, config, needs_file)
        return factory
    return deco


def _load_builtin() -> None:
    import perception.descriptor  # noqa: F401  (registers "descriptor-v1")
    import perception.randconv  # noqa: F401  (registers "randconv-v1")


def backbone_names() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def backbone_spec(name: str) -> BackboneSpec:
    _load_builtin()
    try:
        return _REGISTRY[name]
    except KeyError as err:
        raise RegistryError(f"unknown backbone {name!r}; known: {', '.join(sorted(_REGISTRY))}") from err


def make_backbone(name: str, **kwargs) -> Backbone:
    """Build the backbone registered as `name` (ONNX ones take path=..., sha256=...)."""
    spec = backbone_spec(name)
    if spec.needs_file and "path" not in kwargs:
        raise BackboneError(f"backbone {name!r} needs its ONNX file: make_backbone({name!r}, path=...)")
    return spec.factory(**kwargs)


for _variant in DINOV2_DIMS:
    register_backbone(f"dinov2-{_variant}", dinov2_config(_variant), needs_file=True)(
        lambda path, sha256=None, threads=None, _v=_variant: Dinov2OnnxBackbone(path, _v, sha256, threads))

"""Preprocessing and backbones: crop contract, registry matrix, DINOv2-contract ONNX, export."""
import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from perception.backbone_onnx import Dinov2OnnxBackbone, export_dinov2
from perception.backbones import Backbone, BackboneConfig
from perception.builtin_models import make_backbone, offline_backbone_names
from perception.errors import BackboneError, PreprocessError, RegistryError
from perception.preprocess import make_crop, make_crops, mask_box

OFFLINE = offline_backbone_names()


def _scene_image():
    rgb = np.full((120, 160, 3), 90, np.uint8)
    mask = np.zeros((120, 160), bool)
    mask[30:50, 40:100] = True  # 60 x 20 px part
    rgb[mask] = (200, 40, 40)
    return rgb, mask


def test_crop_masks_fills_pads_square_and_resizes():
    rgb, mask = _scene_image()
    rgb[10, 10] = (1, 2, 3)  # outside the mask: must not leak into the crop
    crop = make_crop(rgb, mask, 30, fill=(0, 0, 255))
    assert crop.shape == (30, 30, 3) and crop.dtype == np.uint8
    # 60 x 20 box -> 60 x 60 square, part occupies rows 20..40 of 60 -> 10..20 of 30
    np.testing.assert_array_equal(crop[15, 5], [200, 40, 40])
    np.testing.assert_array_equal(crop[2, 15], [0, 0, 255])
    np.testing.assert_array_equal(crop[27, 15], [0, 0, 255])
    assert mask_box(mask) == (40, 30, 100, 50)


def test_crop_identical_for_identical_inputs_regardless_of_background():
    rgb, mask = _scene_image()
    other = rgb.copy()
    other[~mask] = np.random.default_rng(0).integers(0, 255, (int((~mask).sum()), 3))
    np.testing.assert_array_equal(make_crop(rgb, mask, 32), make_crop(other, mask, 32))


def test_crop_bad_inputs_are_clear_errors():
    rgb, mask = _scene_image()
    with pytest.raises(PreprocessError, match="empty mask"):
        make_crop(rgb, np.zeros_like(mask), 32)
    one = np.zeros_like(mask)
    one[5, 5] = True
    with pytest.raises(PreprocessError, match="1 x 1 px"):
        make_crop(rgb, one, 32)
    with pytest.raises(PreprocessError, match="differ in size"):
        make_crop(rgb, mask[:10], 32)
    assert make_crops(rgb, [], 32).shape == (0, 32, 32, 3)


@pytest.mark.parametrize("name", OFFLINE)
def test_offline_backbones_contract(name):
    bb = make_backbone(name)
    assert isinstance(bb, Backbone)
    cfg = bb.config
    rgb, mask = _scene_image()
    crops = make_crops(rgb, [mask, mask], cfg.input_size, cfg.fill)
    f = bb.embed(crops)
    assert f.shape == (2, cfg.dim) and f.dtype == np.float32 and np.isfinite(f).all()
    # the same crop at another place in the batch: equal to float32 rounding (BLAS picks its kernels
    # by tile, and on an AVX-512 host the two rows came out 1 ulp apart), bitwise equal across calls
    np.testing.assert_allclose(f[0], f[1], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(make_backbone(name).embed(crops), f)  # frozen across instances
    assert bb.identity == make_backbone(name).identity and len(bb.identity["sha256"]) == 64
    # in-plane rotation by 90 degrees barely changes the feature (parts lie in any orientation)
    rot = np.ascontiguousarray(np.rot90(crops[0]))[None]
    g = bb.embed(rot)[0]
    cos = f[0] @ g / np.linalg.norm(f[0]) / np.linalg.norm(g)
    assert cos > 0.9
    with pytest.raises(BackboneError, match="crops must be uint8"):
        bb.embed(crops.astype(np.float32))


def test_registry_unknown_and_file_required():
    with pytest.raises(RegistryError, match="unknown backbone"):
        make_backbone("resnet-imaginary")
    with pytest.raises(BackboneError, match="needs its ONNX file"):
        make_backbone("dinov2-vitb14")


def _tiny_vit_contract(path, dim=768, tokens=False):
    """[N, 3, 224, 224] -> [N, dim] (or [N, 5, dim] tokens): per-channel means times a fixed matrix."""
    W = np.random.default_rng(0).normal(size=(3, dim)).astype(np.float32)
    nodes = [helper.make_node("ReduceMean", ["pixel_values"], ["m"], axes=[2, 3], keepdims=0),
             helper.make_node("MatMul", ["m", "W"], ["cls"])]
    out_shape = ["N", dim]
    if tokens:
        nodes += [helper.make_node("Unsqueeze", ["cls", "ax"], ["cls3"]),
                  helper.make_node("Concat", ["cls3"] * 5, ["features"], axis=1)]
        out_shape = ["N", 5, dim]
    else:
        nodes[-1].output[0] = "features"
    inits = [numpy_helper.from_array(W, "W"), numpy_helper.from_array(np.array([1], np.int64), "ax")]
    graph = helper.make_graph(nodes, "vit_stub",
                              [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, ["N", 3, 224, 224])],
                              [helper.make_tensor_value_info("features", TensorProto.FLOAT, out_shape)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return W


@pytest.mark.parametrize("tokens", [False, True])
def test_dinov2_onnx_contract_dynamic_batch_and_normalisation(tmp_path, tokens):
    W = _tiny_vit_contract(tmp_path / "vit.onnx", tokens=tokens)
    bb = Dinov2OnnxBackbone(tmp_path / "vit.onnx", "vitb14")
    assert bb.config.input_size == 224 and bb.config.dim == 768
    crops = np.random.default_rng(1).integers(0, 255, (19, 224, 224, 3), dtype=np.uint8)  # > one batch of 16
    f = bb.embed(crops)
    mean = np.array([0.485, 0.456, 0.406]); std = np.array([0.229, 0.224, 0.225])
    want = ((crops / 255.0 - mean) / std).mean(axis=(1, 2)) @ W
    np.testing.assert_allclose(f, want, rtol=1e-4, atol=1e-4)
    assert bb.embed(crops[:1]).shape == (1, 768) and bb.embed(crops[:0]).shape == (0, 768)


def test_dinov2_onnx_refuses_wrong_dim_checksum_and_corrupt_file(tmp_path):
    _tiny_vit_contract(tmp_path / "vit.onnx", dim=768)
    with pytest.raises(BackboneError, match="384"):
        Dinov2OnnxBackbone(tmp_path / "vit.onnx", "vits14")
    with pytest.raises(BackboneError, match="sha256"):
        Dinov2OnnxBackbone(tmp_path / "vit.onnx", "vitb14", sha256="0" * 64)
    (tmp_path / "bad.onnx").write_bytes((tmp_path / "vit.onnx").read_bytes()[:200])
    with pytest.raises(BackboneError, match="corrupt or truncated"):
        Dinov2OnnxBackbone(tmp_path / "bad.onnx")
    with pytest.raises(BackboneError, match="export-dinov2"):
        Dinov2OnnxBackbone(tmp_path / "missing.onnx")


class _TinyEncoder(torch.nn.Module):
    """ViT-S/14-shaped I/O: [N, 3, 224, 224] -> [N, 384]."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.patch = torch.nn.Conv2d(3, 384, 14, 14)
        self.interpolate_antialias = True

    def forward(self, x):
        return self.patch(x).flatten(2).mean(-1)


def test_export_verifies_and_records_checksum(tmp_path):
    model = _TinyEncoder()
    meta = export_dinov2(tmp_path / "vits.onnx", "vits14", model=model)
    assert model.interpolate_antialias is False
    assert meta["dim"] == 384 and meta["opset"] == 17
    bb = Dinov2OnnxBackbone(tmp_path / "vits.onnx", "vits14", sha256=meta["sha256"])
    crops = np.random.default_rng(0).integers(0, 255, (3, 224, 224, 3), dtype=np.uint8)
    x = torch.from_numpy(np.ascontiguousarray(((crops / 255.0 - bb.config.mean) / bb.config.std)
                                              .transpose(0, 3, 1, 2)).astype(np.float32))
    np.testing.assert_allclose(bb.embed(crops), model(x).detach().numpy(), rtol=1e-3, atol=1e-4)
    assert (tmp_path / "vits.json").is_file()


def test_export_without_network_says_what_to_do(tmp_path, monkeypatch):
    def offline(*args, **kwargs):
        raise OSError("Temporary failure in name resolution")

    monkeypatch.setattr(torch.hub, "load", offline)
    with pytest.raises(BackboneError, match="networked machine"):
        export_dinov2(tmp_path / "x.onnx", "vitb14")
    with pytest.raises(BackboneError, match="unknown DINOv2 variant"):
        export_dinov2(tmp_path / "x.onnx", "vitl14")


def test_backbone_config_round_trips_to_json_types():
    d = BackboneConfig(224, 768).to_dict()
    assert d["mean"] == [0.485, 0.456, 0.406] and d["input_size"] == 224

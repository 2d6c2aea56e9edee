"""CALIPER recognition: camera geometry, segmenters, backbones, head, fusion, enrollment, inventory."""
from perception.backbones import (Backbone, BackboneConfig, Dinov2OnnxBackbone, OnnxBackbone, backbone_names,
                                  export_dinov2, make_backbone)
from perception.bank import SupportBank
from perception.embed import Embedder
from perception.enroll import EnrollmentReport, enroll_class
from perception.errors import (BackboneError, InventoryError, PerceptionError, PreprocessError, RegistryError,
                               SegmenterError)
from perception.frames import Detection, Intrinsics, RGBDFrame
from perception.fusion import FusionParams, calibrate, decide
from perception.geometry import Measurement, MeasurementError, MeasureParams, mask_centroid, measure
from perception.inventory import Inventory
from perception.recognizer import Recognition, Recognizer
from perception.segmenters import Segmenter, make_segmenter, segmenter_names
from perception.size_profile import SizeProfile

DEFAULT_BACKBONE = "descriptor-v1"  # provisional; chosen by measured accuracy (bench/bench_perception.py)

__all__ = [
    "Backbone", "BackboneConfig", "BackboneError", "DEFAULT_BACKBONE", "Detection", "Dinov2OnnxBackbone", "Embedder",
    "EnrollmentReport", "FusionParams", "Intrinsics", "Inventory", "InventoryError", "MeasureParams", "Measurement",
    "MeasurementError", "OnnxBackbone", "PerceptionError", "PreprocessError", "RGBDFrame", "Recognition",
    "Recognizer", "RegistryError", "Segmenter", "SegmenterError", "SizeProfile", "SupportBank", "backbone_names",
    "calibrate", "decide", "enroll_class", "export_dinov2", "make_backbone", "make_segmenter", "mask_centroid",
    "measure", "segmenter_names",
]

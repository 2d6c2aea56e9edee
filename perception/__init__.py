"""CALIPER recognition: camera geometry, segmenters, backbones, head, fusion, enrollment, inventory."""
from perception.frames import Detection, Intrinsics, RGBDFrame

__all__ = ["Detection", "Intrinsics", "RGBDFrame"]

"""Typed errors of the perception package; each message names the problem and the fix."""
from __future__ import annotations


class PerceptionError(Exception):
    """Base class of every error raised by perception/."""


class PreprocessError(PerceptionError, ValueError):
    """A crop cannot be made (empty mask, 1-pixel crop, wrong image shape)."""


class SegmenterError(PerceptionError):
    """A segmenter cannot be built or run (missing model file, wrong I/O contract)."""


class BackboneError(PerceptionError):
    """A backbone cannot be built or run (missing/corrupt ONNX, checksum or dimension mismatch)."""


class InventoryError(PerceptionError):
    """An inventory directory cannot be loaded or changed as asked."""


class RegistryError(PerceptionError, KeyError):
    """A name is not in a registry (backbones, segmenters)."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable
        return str(self.args[0]) if self.args else ""

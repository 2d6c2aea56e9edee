"""The `Segmenter` protocol and its name registry.

A segmenter turns an RGBDFrame into class-agnostic `Detection`s (box xyxy pixels, bool H x W
mask, coarse label, score). Register a new one with `@register_segmenter("name")` on a
factory; `make_segmenter(name, **kwargs)` builds it (the inventory/config names it).
"""
from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable

from perception.errors import RegistryError
from perception.frames import Detection, RGBDFrame


@runtime_checkable
class Segmenter(Protocol):
    name: str

    def segment(self, frame: RGBDFrame) -> list[Detection]:
        """Detections in `frame`, highest score first."""
        ...


_FACTORIES: dict[str, Callable[..., Segmenter]] = {}


def register_segmenter(name: str) -> Callable[[Callable[..., Segmenter]], Callable[..., Segmenter]]:
    def deco(factory: Callable[..., Segmenter]) -> Callable[..., Segmenter]:
        if name in _FACTORIES and _FACTORIES[name] is not factory:
            raise RegistryError(f"segmenter name {name!r} is already registered; pick another name")
        _FACTORIES[name] = factory
        return factory
    return deco


def _load_builtin() -> None:
    import perception.segment_depth  # noqa: F401  (registers "depth")
    import perception.segment_yolo  # noqa: F401  (registers "yolov8-seg")


def segmenter_names() -> list[str]:
    _load_builtin()
    return sorted(_FACTORIES)


def make_segmenter(name: str, **kwargs) -> Segmenter:
    """Build the segmenter registered as `name` with its keyword arguments."""
    _load_builtin()
    try:
        factory = _FACTORIES[name]
    except KeyError as err:
        raise RegistryError(f"unknown segmenter {name!r}; known: {', '.join(sorted(_FACTORIES))}") from err
    return factory(**kwargs)

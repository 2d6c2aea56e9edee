"""Crop -> backbone -> head: the embedding e = g_phi(f(x)) of masked parts (unit rows)."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from perception.backbones import Backbone
from perception.head import IdentityHead, OnnxHead
from perception.preprocess import make_crops


class Embedder:
    """Backbone + head. `embed_masks(rgb, masks) -> (N, E)` float32 L2-normalised embeddings;
    crops are made with the backbone's own preprocessing config."""

    def __init__(self, backbone: Backbone, head: OnnxHead | IdentityHead | None = None) -> None:
        self.backbone = backbone
        self.head = head if head is not None else IdentityHead(backbone.config.dim)
        if self.head.in_dim != backbone.config.dim:
            raise ValueError(f"head takes {self.head.in_dim}-d features but backbone {backbone.name} gives "
                             f"{backbone.config.dim}-d")

    @property
    def dim(self) -> int:
        return int(self.head.out_dim)

    def crops(self, rgb: np.ndarray, masks: Sequence[np.ndarray]) -> np.ndarray:
        cfg = self.backbone.config
        return make_crops(rgb, masks, cfg.input_size, cfg.fill)

    def features(self, rgb: np.ndarray, masks: Sequence[np.ndarray]) -> np.ndarray:
        """(N, D) raw backbone features of the masked parts."""
        return self.backbone.embed(self.crops(rgb, masks))

    def embed_crops(self, crops: np.ndarray) -> np.ndarray:
        return self.head.embed(self.backbone.embed(crops))

    def embed_masks(self, rgb: np.ndarray, masks: Sequence[np.ndarray]) -> np.ndarray:
        if len(masks) == 0:
            return np.zeros((0, self.dim), np.float32)
        return self.embed_crops(self.crops(rgb, masks))

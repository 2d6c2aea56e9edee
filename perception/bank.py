"""Support banks: one class's L2-normalised embeddings (K, E) float32, saved as plain .npz.

`sources` (K,) tags where each view came from (e.g. "rendered", "real", "enroll"), so the
support pool of a budget K can be drawn from a chosen subset. No pickle anywhere.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.errors import InventoryError

BANK_FORMAT_VERSION = 1


@dataclass(frozen=True)
class SupportBank:
    """embeddings (K, E) float32 unit rows; sources (K,) str tags."""

    embeddings: np.ndarray
    sources: np.ndarray

    def __post_init__(self) -> None:
        e = np.asarray(self.embeddings, dtype=np.float32)
        s = np.asarray(self.sources, dtype=str)
        if e.ndim != 2 or len(e) == 0:
            raise InventoryError(f"a support bank needs (K >= 1, E) embeddings, got shape {e.shape}")
        if s.shape != (len(e),):
            raise InventoryError(f"support bank has {len(e)} embeddings but {s.shape} source tags")
        norms = np.linalg.norm(e, axis=1)
        if not np.all(np.isfinite(e)) or np.any(np.abs(norms - 1) > 1e-3):
            raise InventoryError("support bank embeddings must be finite and L2-normalised (pass them through the head)")
        object.__setattr__(self, "embeddings", e)
        object.__setattr__(self, "sources", s)

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[1])

    def __len__(self) -> int:
        return len(self.embeddings)

    def pool(self, k: int | None, rng: np.random.Generator | None = None,
             sources: tuple[str, ...] | None = None) -> np.ndarray:
        """Support pool P_c (k, E): all rows (k None or >= K) or k drawn without replacement
        by `rng`, optionally only from rows tagged with one of `sources`."""
        rows = np.arange(len(self))
        if sources is not None:
            rows = rows[np.isin(self.sources, sources)]
            if len(rows) == 0:
                raise InventoryError(f"no support views tagged {sources}; tags present: {sorted(set(self.sources))}")
        if k is None or k >= len(rows):
            return self.embeddings[rows]
        if rng is None:
            raise ValueError("drawing a support pool of size k needs an explicit rng")
        return self.embeddings[np.sort(rng.choice(rows, k, replace=False))]

    def save(self, path: str | Path) -> None:
        with open(path, "wb") as f:
            np.savez(f, format_version=np.array(BANK_FORMAT_VERSION), embeddings=self.embeddings,
                     sources=self.sources)

    @classmethod
    def load(cls, path: str | Path) -> "SupportBank":
        try:
            with np.load(path, allow_pickle=False) as z:
                version = int(z["format_version"])
                emb, src = z["embeddings"], z["sources"]
        except FileNotFoundError as err:
            raise InventoryError(f"support bank {path} is missing; restore the inventory directory or re-enroll "
                                 "the class") from err
        except (ValueError, KeyError, OSError, EOFError) as err:
            raise InventoryError(f"support bank {path} is unreadable ({err}); it is truncated or not a bank, "
                                 "re-enroll the class") from err
        if version != BANK_FORMAT_VERSION:
            raise InventoryError(f"support bank {path} has format version {version}; this code reads "
                                 f"{BANK_FORMAT_VERSION}: re-enroll the class with this version")
        return cls(emb, src)

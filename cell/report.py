"""Writing a command's summary as JSON (`--report FILE`)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def to_plain(value):
    if isinstance(value, dict):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def write_report(path: str | Path | None, summary: dict) -> None:
    """Write `summary` as indented JSON to `path` (no-op when path is None)."""
    if path is None:
        return
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(to_plain(summary), indent=2) + "\n")

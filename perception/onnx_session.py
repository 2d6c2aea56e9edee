"""Opening an ONNX model with onnxruntime on the CPU, with an error that names the file."""
from __future__ import annotations

from pathlib import Path


def open_cpu_session(path: str | Path, error: type[Exception], hint: str, threads: int | None = None):
    """onnxruntime.InferenceSession of `path` on the CPUExecutionProvider (`threads` intra-op
    threads when given). A file onnxruntime cannot load raises `error` naming the file, the
    runtime's reason and `hint` (what the user should do)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime raises its own Fail / InvalidGraph / NoSuchFile types
        raise error(f"onnxruntime cannot load {path} ({err}); {hint}") from err

"""The embedding head g_phi (Sec. 4.3): MLP D -> 512 -> 256, L2-normalised output.

Trained episodically with the soft nearest-neighbour objective in sim-to-real episodes: each
episode samples n_way classes, K supports per class from the *support* pool (rendered views)
and n_query queries per class from the *query* pool (real images / real turntable frames);
for a query q, p(c | q) = sum_{s in S_c} exp(<q, s>/tau) / sum_{s in S} exp(<q, s>/tau), and the
loss is the mean -log p(y_q | q). Torch is used for training and export only; inference runs
the exported ONNX on onnxruntime (`OnnxHead`).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from perception.checksums import sha256_file
from perception.errors import PerceptionError
from perception.onnx_session import open_cpu_session

HIDDEN_DIM = 512
EMBED_DIM = 256


class HeadError(PerceptionError):
    """The head cannot be trained, exported or loaded as asked."""


def l2_normalise(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Rows of x scaled to unit L2 norm (zero rows stay zero)."""
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), eps)


def build_head(in_dim: int, seed: int = 0):
    """Torch MLP in_dim -> 512 -> 256 with an L2-normalising output, weights seeded."""
    import torch
    from torch import nn

    class Head(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.fc1 = nn.Linear(in_dim, HIDDEN_DIM)
            self.fc2 = nn.Linear(HIDDEN_DIM, EMBED_DIM)

        def forward(self, x):
            y = self.fc2(torch.relu(self.fc1(x)))
            return y / torch.clamp(torch.linalg.vector_norm(y, dim=-1, keepdim=True), min=1e-12)

    gen_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    head = Head()
    torch.random.set_rng_state(gen_state)  # do not disturb the caller's global torch RNG
    return head


@dataclass(frozen=True)
class EpisodeConfig:
    """k_shot: supports per class (the support budget K used at inference); n_way: classes per
    episode (capped at the number available); n_query: queries per class; tau: temperature."""

    k_shot: int = 10
    n_way: int = 8
    n_query: int = 4
    episodes: int = 2000
    lr: float = 1e-3
    weight_decay: float = 1e-4
    tau: float = 0.1
    seed: int = 0


def _index_by_class(labels: np.ndarray) -> dict:
    return {c: np.flatnonzero(labels == c) for c in np.unique(labels)}


def train_head(support_feats: np.ndarray, support_labels: np.ndarray, query_feats: np.ndarray,
               query_labels: np.ndarray, config: EpisodeConfig = EpisodeConfig(), progress: bool = True,
               num_threads: int = 1):
    """Train the head on backbone features; returns (torch head, per-episode losses (E,)).

    support_feats (Ns, D) from rendered views, query_feats (Nq, D) from real images; labels are
    class ids (any hashable numpy values). Only classes present in both pools take part.
    Deterministic for a given config.seed (numpy Generator for sampling, seeded torch init) and
    thread count; num_threads=1 by default: the episodes are tiny and thread hand-off dominates
    (measured 50x slower with 2 threads on a shared 2-core machine)."""
    import torch

    sf, qf = np.asarray(support_feats, np.float32), np.asarray(query_feats, np.float32)
    sl, ql = np.asarray(support_labels), np.asarray(query_labels)
    if sf.ndim != 2 or qf.ndim != 2 or sf.shape[1] != qf.shape[1]:
        raise HeadError(f"support {sf.shape} and query {qf.shape} features must be (N, D) with the same D")
    if len(sf) != len(sl) or len(qf) != len(ql):
        raise HeadError("one label per feature row is needed in both pools")
    s_idx, q_idx = _index_by_class(sl), _index_by_class(ql)
    classes = sorted(set(s_idx) & set(q_idx))
    if len(classes) < 2:
        raise HeadError(f"episodes need >= 2 classes present in both pools, found {len(classes)}")
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        return run_episodes(sf, qf, s_idx, q_idx, classes, config, soft_nn_loss, "head episodes", progress)
    finally:
        torch.set_num_threads(prev_threads)


def soft_nn_loss(es, eq, n_way: int, config: EpisodeConfig):
    """Soft nearest-neighbour loss of one episode: mean over queries of -log p(y_q | q) with
    p(c | q) = sum_{s in S_c} exp(<q, s>/tau) / sum_{s in S} exp(<q, s>/tau). es (n_way*k_shot, E)
    and eq (n_way*n_query, E) unit embeddings, grouped by episode class in order."""
    import torch

    s_lab = torch.arange(n_way).repeat_interleave(config.k_shot)
    q_lab = torch.arange(n_way).repeat_interleave(config.n_query)
    logits = eq @ es.T / config.tau  # (nq, ns)
    same = q_lab[:, None] == s_lab[None, :]
    log_num = torch.logsumexp(logits.masked_fill(~same, float("-inf")), dim=1)
    return (torch.logsumexp(logits, dim=1) - log_num).mean()


def run_episodes(sf: np.ndarray, qf: np.ndarray, s_idx: dict, q_idx: dict, classes: list,
                 config: EpisodeConfig, episode_loss: Callable, desc: str, progress: bool,
                 supports_first: bool = False):
    """Train a fresh `build_head` with AdamW over `config.episodes` sim-to-real episodes; returns
    (torch head in eval mode, per-episode losses (E,)).

    sf (Ns, D) / qf (Nq, D) float32 support / query features; s_idx / q_idx map each class in
    `classes` (>= 2, present in both) to its row indices. Each episode draws n_way classes, then
    k_shot support and n_query query rows per class (with replacement only where a class has too
    few) from a numpy Generator seeded with config.seed, and minimises
    `episode_loss(es, eq, n_way, config)` on their head embeddings (see `soft_nn_loss`).
    supports_first draws all classes' supports before any queries instead of class by class: the
    same distribution, kept so each trainer's seeded runs reproduce the heads it trained before."""
    import torch
    from tqdm import tqdm

    rng = np.random.default_rng(config.seed)
    head = build_head(sf.shape[1], config.seed)
    opt = torch.optim.AdamW(head.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    S, Q = torch.from_numpy(sf), torch.from_numpy(qf)
    n_way = min(config.n_way, len(classes))
    losses = np.empty(config.episodes)

    def draw(pool: np.ndarray, n: int) -> np.ndarray:
        return rng.choice(pool, n, replace=len(pool) < n)

    head.train()
    for ep in tqdm(range(config.episodes), desc=desc, disable=not progress):
        way = [classes[i] for i in rng.choice(len(classes), n_way, replace=False)]
        if supports_first:
            s_rows = [draw(s_idx[c], config.k_shot) for c in way]
            q_rows = [draw(q_idx[c], config.n_query) for c in way]
        else:
            pairs = [(draw(s_idx[c], config.k_shot), draw(q_idx[c], config.n_query)) for c in way]
            s_rows, q_rows = [s for s, _ in pairs], [q for _, q in pairs]
        loss = episode_loss(head(S[np.concatenate(s_rows)]), head(Q[np.concatenate(q_rows)]), n_way, config)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses[ep] = float(loss.detach())
    head.eval()
    return head, losses


def export_head_onnx(head, out_path: str | Path, in_dim: int, atol: float = 1e-5, seed: int = 0) -> str:
    """Export the torch head to ONNX (input `features` [N, D], output `embedding` [N, 256],
    dynamic N, opset 17), check onnxruntime against torch on 5 rows; returns the sha256."""
    import onnxruntime as ort
    import torch

    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    head = head.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(head, (torch.zeros(1, in_dim),), str(out_path), input_names=["features"],
                          output_names=["embedding"], opset_version=17, dynamo=False,
                          dynamic_axes={"features": {0: "n"}, "embedding": {0: "n"}})
    x = torch.from_numpy(np.random.default_rng(seed).normal(size=(5, in_dim)).astype(np.float32))
    with torch.no_grad():
        want = head(x).numpy()
    got = ort.InferenceSession(str(out_path), providers=["CPUExecutionProvider"]).run(None, {"features": x.numpy()})[0]
    if got.shape != want.shape or not np.allclose(got, want, atol=atol):
        raise HeadError(f"exported head {out_path} disagrees with torch; do not use it")
    return sha256_file(out_path)


class OnnxHead:
    """The exported head on onnxruntime: (N, D) float32 features -> (N, 256) unit embeddings."""

    def __init__(self, path: str | Path, sha256: str | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise HeadError(f"head ONNX {self.path} does not exist")
        self.sha256 = sha256_file(self.path)
        if sha256 is not None and sha256 != self.sha256:
            raise HeadError(f"{self.path} has sha256 {self.sha256[:12]}..., expected {sha256[:12]}...: corrupted "
                            "or replaced; restore it from the inventory's source or retrain")
        self.session = open_cpu_session(self.path, HeadError, "the file is corrupt or truncated")
        inp, out = self.session.get_inputs()[0], self.session.get_outputs()[0]
        self.input_name = inp.name
        self.in_dim, self.out_dim = inp.shape[-1], out.shape[-1]

    def embed(self, features: np.ndarray) -> np.ndarray:
        f = np.asarray(features, np.float32)
        if f.ndim != 2 or f.shape[1] != self.in_dim:
            raise HeadError(f"head expects (N, {self.in_dim}) features, got {f.shape}")
        if len(f) == 0:
            return np.zeros((0, self.out_dim), np.float32)
        return l2_normalise(self.session.run(None, {self.input_name: f})[0])


class IdentityHead:
    """No trained head: L2-normalised backbone features (the "raw backbone" baseline)."""

    def __init__(self, dim: int) -> None:
        self.in_dim = self.out_dim = dim
        self.sha256 = None

    def embed(self, features: np.ndarray) -> np.ndarray:
        f = np.asarray(features, np.float32)
        if f.ndim != 2 or f.shape[1] != self.in_dim:
            raise HeadError(f"expected (N, {self.in_dim}) features, got {f.shape}")
        return l2_normalise(f)

"""Baselines of Sec. 5 that perception/ does not provide: ProtoNet (episodic training with
mean-prototype classification, on perception's head architecture) and a multinomial logistic
regression on frozen backbone features. Torch trains both; inputs/outputs are numpy."""
from __future__ import annotations

import numpy as np

from perception.head import EpisodeConfig, HeadError, l2_normalise, run_episodes


def train_protonet_head(support_feats: np.ndarray, support_labels: np.ndarray, query_feats: np.ndarray,
                        query_labels: np.ndarray, config: EpisodeConfig = EpisodeConfig(), progress: bool = False):
    """Head D -> 512 -> 256 (perception.head.build_head) trained with the prototypical loss:
    p(c | q) = softmax_c(<q, mean(S_c)/|mean(S_c)|> / tau), supports from `support_*` (rendered),
    queries from `query_*` (real). Returns (torch head, losses (E,))."""
    sf, qf = np.asarray(support_feats, np.float32), np.asarray(query_feats, np.float32)
    sl, ql = np.asarray(support_labels), np.asarray(query_labels)
    classes = sorted(set(sl.tolist()) & set(ql.tolist()))
    if len(classes) < 2:
        raise HeadError(f"ProtoNet episodes need >= 2 classes in both pools, found {len(classes)}")
    s_idx = {c: np.flatnonzero(sl == c) for c in classes}
    q_idx = {c: np.flatnonzero(ql == c) for c in classes}
    return run_episodes(sf, qf, s_idx, q_idx, classes, config, prototype_loss, "protonet episodes", progress,
                        supports_first=True)


def prototype_loss(es, eq, n_way: int, config: EpisodeConfig):
    """Prototypical loss of one episode: cross-entropy of softmax_c(<q, mean(S_c)/|mean(S_c)|> / tau).
    es (n_way*k_shot, E) and eq (n_way*n_query, E) embeddings, grouped by episode class in order."""
    import torch

    protos = es.reshape(n_way, config.k_shot, -1).mean(dim=1)
    protos = protos / torch.clamp(torch.linalg.vector_norm(protos, dim=-1, keepdim=True), min=1e-12)
    logits = eq @ protos.T / config.tau
    y = torch.arange(n_way).repeat_interleave(config.n_query)
    return torch.nn.functional.cross_entropy(logits, y)


def prototype_scores(queries: np.ndarray, pools: list[np.ndarray]) -> np.ndarray:
    """(Q, C) cosine of each unit query to each class's normalised mean prototype."""
    protos = l2_normalise(np.stack([np.asarray(p, np.float32).mean(axis=0) for p in pools]))
    return np.asarray(queries, np.float32) @ protos.T


class LinearClassifier:
    """Multinomial logistic regression on L2-normalised frozen features, class-balanced
    weights, L2 penalty `l2`; fitted by full-batch L-BFGS (deterministic)."""

    def __init__(self, l2: float = 1e-3, iters: int = 200) -> None:
        self.l2, self.iters = l2, iters
        self.W = self.b = None

    def fit(self, feats: np.ndarray, labels: np.ndarray, n_classes: int) -> "LinearClassifier":
        import torch

        X = torch.from_numpy(l2_normalise(feats))
        y = torch.from_numpy(np.asarray(labels, np.int64))
        counts = np.bincount(np.asarray(labels, int), minlength=n_classes).astype(np.float64)
        w = np.where(counts > 0, len(labels) / (n_classes * np.maximum(counts, 1)), 0.0)
        cw = torch.from_numpy(w.astype(np.float32))
        W = torch.zeros(X.shape[1], n_classes, requires_grad=True)
        b = torch.zeros(n_classes, requires_grad=True)
        opt = torch.optim.LBFGS([W, b], lr=1.0, max_iter=self.iters, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            loss = torch.nn.functional.cross_entropy(X @ W * 10.0 + b, y, weight=cw) + self.l2 * (W * W).sum()
            loss.backward()
            return loss
        opt.step(closure)
        self.W, self.b = W.detach().numpy() * 10.0, b.detach().numpy()
        return self

    def predict(self, feats: np.ndarray) -> np.ndarray:
        return np.argmax(l2_normalise(feats) @ self.W + self.b, axis=1)

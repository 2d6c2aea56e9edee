"""Baselines of Sec. 5 that perception/ does not provide: ProtoNet (episodic training with
mean-prototype classification, on perception's head architecture) and a multinomial logistic
regression on frozen backbone features. Torch trains both; inputs/outputs are numpy."""
from __future__ import annotations

import numpy as np
from tqdm import tqdm

from perception.head import EpisodeConfig, HeadError, build_head, l2_normalise


def train_protonet_head(support_feats: np.ndarray, support_labels: np.ndarray, query_feats: np.ndarray,
                        query_labels: np.ndarray, config: EpisodeConfig = EpisodeConfig(), progress: bool = False):
    """Head D -> 512 -> 256 (perception.head.build_head) trained with the prototypical loss:
    p(c | q) = softmax_c(<q, mean(S_c)/|mean(S_c)|> / tau), supports from `support_*` (rendered),
    queries from `query_*` (real). Returns (torch head, losses (E,))."""
    import torch

    sf, qf = np.asarray(support_feats, np.float32), np.asarray(query_feats, np.float32)
    sl, ql = np.asarray(support_labels), np.asarray(query_labels)
    classes = sorted(set(sl.tolist()) & set(ql.tolist()))
    if len(classes) < 2:
        raise HeadError(f"ProtoNet episodes need >= 2 classes in both pools, found {len(classes)}")
    s_idx = {c: np.flatnonzero(sl == c) for c in classes}
    q_idx = {c: np.flatnonzero(ql == c) for c in classes}
    rng = np.random.default_rng(config.seed)
    head = build_head(sf.shape[1], config.seed)
    opt = torch.optim.AdamW(head.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    S, Q = torch.from_numpy(sf), torch.from_numpy(qf)
    n_way = min(config.n_way, len(classes))
    losses = np.empty(config.episodes)
    head.train()
    for ep in tqdm(range(config.episodes), desc="protonet episodes", disable=not progress):
        way = [classes[i] for i in rng.choice(len(classes), n_way, replace=False)]
        s_rows = np.concatenate([rng.choice(s_idx[c], config.k_shot, replace=len(s_idx[c]) < config.k_shot)
                                 for c in way])
        q_rows = np.concatenate([rng.choice(q_idx[c], config.n_query, replace=len(q_idx[c]) < config.n_query)
                                 for c in way])
        es = head(S[s_rows]).reshape(n_way, config.k_shot, -1).mean(dim=1)
        es = es / torch.clamp(torch.linalg.vector_norm(es, dim=-1, keepdim=True), min=1e-12)
        logits = head(Q[q_rows]) @ es.T / config.tau
        y = torch.arange(n_way).repeat_interleave(config.n_query)
        loss = torch.nn.functional.cross_entropy(logits, y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses[ep] = float(loss.detach())
    head.eval()
    return head, losses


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

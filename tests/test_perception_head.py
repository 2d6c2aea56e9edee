"""Episodic head: seeded determinism, the soft nearest-neighbour objective learns a sim-to-real
shift, and the exported ONNX agrees with torch."""
import numpy as np
import pytest
import torch

from perception.errors import PerceptionError
from perception.head import (EMBED_DIM, EpisodeConfig, HeadError, OnnxHead, build_head, export_head_onnx,
                             l2_normalise, train_head)

D, C = 24, 6


def _pools(seed=0):
    """Rendered supports and real queries of C classes; the real domain adds a large common
    offset and scrambles half the dimensions (nuisance), so raw matching across pools is poor."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(C, D))
    sl = np.repeat(np.arange(C), 20)
    ql = np.repeat(np.arange(C), 24)
    sf = centres[sl] + 0.3 * rng.normal(size=(len(sl), D))
    qf = centres[ql] + 0.3 * rng.normal(size=(len(ql), D))
    qf[:, 2 * D // 3:] = 2.0 * rng.normal(size=(len(ql), D - 2 * D // 3))  # real-domain nuisance
    qf += 1.5
    return sf.astype(np.float32), sl, qf.astype(np.float32), ql


def _nn_accuracy(s_emb, sl, q_emb, ql):
    sims = l2_normalise(q_emb) @ l2_normalise(s_emb).T
    scores = np.stack([sims[:, sl == c].max(axis=1) for c in range(C)], axis=1)
    return float(np.mean(scores.argmax(axis=1) == ql))


CFG = EpisodeConfig(k_shot=5, n_way=4, n_query=3, episodes=150, lr=3e-3, seed=7)


def test_training_is_deterministic_and_learns_sim_to_real():
    sf, sl, qf, ql = _pools()
    head1, loss1 = train_head(sf, sl, qf[::2], ql[::2], CFG, progress=False)
    head2, loss2 = train_head(sf, sl, qf[::2], ql[::2], CFG, progress=False)
    np.testing.assert_array_equal(loss1, loss2)
    for p1, p2 in zip(head1.parameters(), head2.parameters()):
        assert torch.equal(p1, p2)
    assert loss1[-20:].mean() < 0.5 * loss1[:20].mean()
    with torch.no_grad():
        es = head1(torch.from_numpy(sf)).numpy()
        eq = head1(torch.from_numpy(qf[1::2])).numpy()  # held-out real queries
    raw = _nn_accuracy(sf, sl, qf[1::2], ql[1::2])
    trained = _nn_accuracy(es, sl, eq, ql[1::2])
    assert trained >= 0.9 and trained > raw
    np.testing.assert_allclose(np.linalg.norm(eq, axis=1), 1.0, rtol=1e-5)


def test_build_head_shapes_and_does_not_touch_global_rng():
    state = torch.random.get_rng_state()
    h = build_head(D, seed=3)
    assert torch.equal(state, torch.random.get_rng_state())
    assert h(torch.zeros(2, D)).shape == (2, EMBED_DIM)
    assert h.fc1.out_features == 512


def test_onnx_export_matches_torch_and_runs_dynamic_batch(tmp_path):
    head = build_head(D, seed=1)
    sha = export_head_onnx(head, tmp_path / "head.onnx", D)
    onnx_head = OnnxHead(tmp_path / "head.onnx", sha)
    x = np.random.default_rng(0).normal(size=(11, D)).astype(np.float32)
    with torch.no_grad():
        want = head(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(onnx_head.embed(x), want, atol=1e-5)
    assert onnx_head.embed(x[:0]).shape == (0, EMBED_DIM)
    with pytest.raises(HeadError, match=f"expects \\(N, {D}\\)"):
        onnx_head.embed(np.zeros((2, D + 1), np.float32))
    with pytest.raises(HeadError, match="sha256"):
        OnnxHead(tmp_path / "head.onnx", "f" * 64)


def test_training_input_errors():
    sf, sl, qf, ql = _pools()
    with pytest.raises(HeadError, match=">= 2 classes"):
        train_head(sf, np.zeros(len(sf)), qf, np.ones(len(qf)), CFG, progress=False)
    with pytest.raises(PerceptionError, match="same D"):
        train_head(sf, sl, qf[:, :3], ql, CFG, progress=False)

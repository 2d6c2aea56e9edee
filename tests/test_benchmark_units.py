"""Benchmark statistics and layout on hand-made cases (no rendering)."""
import numpy as np
import pytest

from perception.benchmark import layout as L
from perception.benchmark.metrics import (greedy_match, interference, mask_iou_matrix, mcnemar, mcnemar_exact,
                                          separability, separability_matrix)


def test_mcnemar_exact_matches_hand_computed_binomial():
    # b=1, c=5: n=6, P[X<=1] = (1 + 6) / 64, two-sided p = 14/64
    assert mcnemar_exact(1, 5) == pytest.approx(14 / 64)
    assert mcnemar_exact(5, 1) == pytest.approx(14 / 64)
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(3, 3) == 1.0
    # b=0, c=10: 2 * 2^-10
    assert mcnemar_exact(0, 10) == pytest.approx(2 / 1024)
    a = np.array([1, 1, 0, 0, 1], bool)
    b = np.array([0, 1, 1, 0, 0], bool)
    r = mcnemar(a, b)
    assert (r["b"], r["c"]) == (2, 1)


def test_greedy_iou_matching_on_hand_made_masks():
    gt = [np.zeros((10, 10), bool) for _ in range(2)]
    gt[0][0:4, 0:4] = True
    gt[1][5:9, 5:9] = True
    d0 = np.zeros((10, 10), bool); d0[0:4, 0:3] = True          # IoU 12/16 with gt0
    d1 = np.zeros((10, 10), bool); d1[0:4, 0:4] = True          # IoU 1 with gt0, lower score
    d2 = np.zeros((10, 10), bool); d2[5:9, 5:7] = True          # IoU 8/16 = 0.5 with gt1
    ious = mask_iou_matrix([d0, d1, d2], gt)
    assert ious[1, 0] == pytest.approx(1.0) and ious[0, 0] == pytest.approx(0.75)
    m = greedy_match(ious, [0.9, 0.5, 0.7], 0.5)
    # d0 has the highest score and takes gt0 although d1 fits it better; d1 is left unmatched
    assert sorted((d, g) for d, g, _ in m) == [(0, 0), (2, 1)]
    assert greedy_match(ious, [0.9, 0.5, 0.7], 0.51) == [(0, 0, pytest.approx(0.75))]


def test_rle_and_depth_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    for _ in range(20):
        m = rng.random((13, 7)) < rng.random()
        assert np.array_equal(L.rle_decode(L.rle_encode(m)), m)
    m = np.zeros((3, 3), bool); m[0, 0] = True
    assert L.rle_encode(m)["counts"] == [0, 1, 8]      # pycocotools' column-major convention
    d = rng.uniform(0.3, 2.0, (5, 6)).astype(np.float32); d[0, 0] = 0
    L.write_depth(tmp_path / "d.png", d)
    back = L.read_depth(tmp_path / "d.png")
    assert np.abs(back - d).max() <= 0.0005 + 1e-6 and back[0, 0] == 0
    poly = L.polygons_to_mask([[1, 1, 4, 1, 4, 4, 1, 4]], 6, 6)
    assert poly[2, 2] and not poly[5, 5]


def test_separability_and_interference():
    assert separability(np.array([1.0, 1.2, 0.8]), np.zeros(3)) == pytest.approx(1.0 / 0.2)
    rng = np.random.default_rng(1)
    a = rng.normal(size=(20, 8)); a /= np.linalg.norm(a, axis=1, keepdims=True)
    S = separability_matrix([a, a[::-1].copy(), -a])
    assert np.isnan(S[0, 0]) and S[0, 2] > S[0, 1]     # identical banks are not separable, opposite ones are
    e = np.array([[0.9, 0.1], [0.2, 0.3]])
    n_small, n_full = np.array([[0.5], [0.35]]), np.array([[0.95], [0.4]])
    assert interference(e, n_small).tolist() == [False, True]
    assert np.all(interference(e, n_small) <= interference(e, n_full))   # Proposition 1

"""perception.fusion.calibrate's posterior objective (what `onboard --live` calibrates with): on
held-out data that is mostly right anyway, argmax accuracy is set by single rows and chooses a
size weight under which a look-alike pair is never sure; the mean log posterior does not."""
from __future__ import annotations

import numpy as np
import pytest

from perception.fusion import FusionParams, calibrate, fuse, true_class_log_posterior

TAU = 0.1
THETAS = np.array([0.0, 0.12, 0.4])
LAMBDAS = np.array([0.0005, 0.002, 0.02, 0.08])


def lookalike_held_out() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(scores, L, labels) of 12 held-out views over 4 classes: classes 0 and 1 look alike and
    differ in size. 10 views of class 0 look a little more like 0 (gap 0.01) and measure like 0;
    one view of class 0 looks a little more like 1 (gap 0.005) and measures like 0 (right only
    once lambda > 0.0006); one view of class 2 has a bad mask: it looks like 2 (gap 0.02) but
    measures like 3 (wrong once lambda > 0.0033). Accuracy is 1 only at lambda 0.002."""
    rows, L, y = [], [], []
    for _ in range(10):
        rows.append([0.60, 0.59, -0.5, -0.5]); L.append([0.0, -8.0, -20.0, -20.0]); y.append(0)
    rows.append([0.595, 0.60, -0.5, -0.5]); L.append([0.0, -8.0, -20.0, -20.0]); y.append(0)
    rows.append([-0.5, -0.5, 0.70, 0.68]); L.append([-20.0, -20.0, -6.0, 0.0]); y.append(2)
    return np.array(rows), np.array(L), np.array(y)


def test_accuracy_chooses_the_knife_edge_the_posterior_objective_does_not():
    s, L, y = lookalike_held_out()
    acc = calibrate(s, L, y, THETAS, LAMBDAS)
    assert acc.params.lam == 0.002 and acc.accuracy == 1.0           # the one setting all 12 rows are right at
    post = calibrate(s, L, y, THETAS, LAMBDAS, objective="log_posterior", tau=TAU)
    assert post.params == FusionParams(0.12, 0.02) and post.accuracy == pytest.approx(11 / 12)
    assert post.objective == "log_posterior" and post.grid_objective.shape == (3, 4)

    def sure(params: FusionParams) -> float:   # share of the look-alike views with a true-class posterior >= 0.8
        p = np.exp(true_class_log_posterior(fuse(s, L, params)[0], y, TAU))
        return float(np.mean(p[:10] >= 0.8))
    assert sure(acc.params) == 0.0 and sure(post.params) == 1.0


def test_the_default_objective_is_accuracy_and_bad_arguments_are_refused():
    s, L, y = lookalike_held_out()
    assert calibrate(s, L, y, THETAS, LAMBDAS).objective == "accuracy"
    with pytest.raises(ValueError, match="objective 'loss'"):
        calibrate(s, L, y, objective="loss")
    with pytest.raises(ValueError, match="positive temperature"):
        calibrate(s, L, y, objective="log_posterior", tau=0.0)


def test_true_class_log_posterior_is_the_softmax_of_the_label():
    fused = np.array([[0.5, 0.4], [0.1, 0.3]])
    lp = true_class_log_posterior(fused, np.array([0, 0]), TAU)
    assert np.exp(lp) == pytest.approx([1 / (1 + np.exp(-1.0)), 1 / (1 + np.exp(2.0))])

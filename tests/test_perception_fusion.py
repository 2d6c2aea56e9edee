"""Scoring and fusion equations (Sec. 4.3-4.5) against hand-computed values, plus properties."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from perception.fusion import (FusionParams, appearance_margin, appearance_scores, calibrate, capture_set,
                               decide, fuse, normalise_log_likelihoods, size_log_likelihoods)
from perception.geometry import Measurement
from perception.size_profile import SIGMA_FLOOR, SizeProfile


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_max_over_support_cosine_hand_values():
    q = _unit([[1.0, 0.0]])
    pools = [_unit([[0.0, 1.0], [1.0, 1.0]]), _unit([[1.0, 0.2]])]
    s = appearance_scores(q, pools)
    np.testing.assert_allclose(s, [[1 / math.sqrt(2), 1 / math.sqrt(1.04)]], rtol=1e-6)


def test_margin_is_gap_of_two_largest():
    np.testing.assert_allclose(appearance_margin(np.array([[0.3, 0.9, 0.85, 0.1]])), [0.05])
    assert appearance_margin(np.array([[0.4]]))[0] == np.inf


def test_size_profile_from_extents_and_floor():
    ext = np.array([[0.10, 0.02], [0.12, 0.02], [0.11, 0.02]])
    p = SizeProfile.from_extents(ext)
    la = np.log([0.10, 0.12, 0.11])
    assert p.mu_a == pytest.approx(la.mean())
    assert p.sigma_a == pytest.approx(max(la.std(ddof=1), SIGMA_FLOOR))
    assert p.sigma_a > SIGMA_FLOOR  # spread 0.09 in log space, above the floor
    assert p.mu_b == pytest.approx(math.log(0.02)) and p.sigma_b == SIGMA_FLOOR  # identical -> floored
    assert SizeProfile.from_extents(np.array([[0.1, 0.05]])).sigma_a == SIGMA_FLOOR


def test_log_likelihood_hand_value():
    p = SizeProfile(mu_a=math.log(0.1), sigma_a=0.1, mu_b=math.log(0.02), sigma_b=0.06, n=5)
    a, b = 0.1 * math.exp(0.05), 0.02 * math.exp(-0.12)
    expected = -0.5 * 0.5 ** 2 - math.log(0.1) - 0.5 * 2.0 ** 2 - math.log(0.06)
    assert p.log_likelihood(a, b) == pytest.approx(expected, rel=1e-12)


def test_normalisation_and_unreliable_constant():
    ell = np.array([1.0, 2.0, 0.5])
    L = normalise_log_likelihoods(ell, 3)
    np.testing.assert_allclose(L, ell - math.log(math.exp(1) + math.exp(2) + math.exp(0.5)))
    np.testing.assert_allclose(np.exp(L).sum(), 1.0)
    bad = Measurement(None, None, False, "empty mask")
    assert size_log_likelihoods([], bad) is None
    np.testing.assert_array_equal(normalise_log_likelihoods(None, 3), np.zeros(3))


def test_fused_score_hand_value_and_gate():
    s = np.array([[0.80, 0.75, 0.10], [0.90, 0.50, 0.10]])
    L = np.array([[-3.0, -0.1, -5.0], [-3.0, -0.1, -5.0]])
    out, m, fired = fuse(s, L, FusionParams(theta=0.12, lam=0.0173))
    np.testing.assert_allclose(m, [0.05, 0.40])
    np.testing.assert_array_equal(fired, [True, False])
    np.testing.assert_allclose(out[0], [0.80 - 0.0173 * 3.0, 0.75 - 0.0173 * 0.1, 0.10 - 0.0173 * 5.0])
    np.testing.assert_array_equal(out[1], s[1])
    assert np.argmax(out[0]) == 1  # size evidence flips the ambiguous decision


def test_decide_uses_size_only_when_reliable():
    profiles = [SizeProfile(math.log(0.05), 0.06, math.log(0.01), 0.06, 10),
                SizeProfile(math.log(0.07), 0.06, math.log(0.014), 0.06, 10)]
    s = np.array([0.81, 0.80])
    big = Measurement(0.07, 0.014, True)
    assert decide(s, profiles, big).index == 1 and decide(s, profiles, big).fused
    unreliable = Measurement(None, None, False, "no valid depth")
    d = decide(s, profiles, unreliable)
    assert d.index == 0 and d.fused  # gate fired, but L is constant: appearance decides
    np.testing.assert_allclose(d.fused_scores, s)


@settings(max_examples=200, deadline=None)
@given(s=arrays(np.float64, (6, 4), elements=st.floats(-1, 1)),
       L=arrays(np.float64, (6, 4), elements=st.floats(-50, 0)),
       theta=st.floats(0, 0.5), lam=st.floats(0, 2))
def test_fusion_never_changes_a_decision_with_margin_at_least_theta(s, L, theta, lam):
    out, m, fired = fuse(s, L, FusionParams(theta, lam))
    confident = m >= theta
    np.testing.assert_array_equal(np.argmax(out[confident], axis=1), np.argmax(s[confident], axis=1))
    assert not fired[confident].any()


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_new=st.integers(1, 3), dim=st.integers(2, 8))
def test_proposition1_bounded_interference(seed, n_new, dim):
    """For random subsets P_n of the enrollment banks B_n, C(P) is contained in C(B)."""
    rng = np.random.default_rng(seed)
    queries = _unit(rng.normal(size=(40, dim)))
    existing = [_unit(rng.normal(size=(rng.integers(1, 6), dim))) for _ in range(3)]
    banks = [_unit(rng.normal(size=(rng.integers(1, 8), dim))) for _ in range(n_new)]
    subsets = [b[rng.permutation(len(b))[: rng.integers(1, len(b) + 1)]] for b in banks]
    s_e = appearance_scores(queries, existing)
    c_full = capture_set(s_e, appearance_scores(queries, banks))
    c_sub = capture_set(s_e, appearance_scores(queries, subsets))
    assert not (c_sub & ~c_full).any()
    assert c_sub.sum() <= c_full.sum()


def test_calibrate_grid_and_tie_break():
    # class 0 and 1 are appearance-ambiguous; size evidence points at the truth for row 0
    s = np.array([[0.50, 0.52, 0.0], [0.90, 0.20, 0.0]])
    L = np.array([[-0.01, -4.0, -9.0], [-0.01, -4.0, -9.0]])
    y = np.array([0, 0])
    cal = calibrate(s, L, y, thetas=np.array([0.0, 0.01, 0.03, 0.5]), lambdas=np.array([0.001, 0.01, 0.1]))
    assert cal.accuracy == 1.0
    # lam * 3.99 must beat the 0.02 gap (lambda >= 0.01) and theta must exceed 0.02; of the tied
    # settings, (0.03, 0.01) is the closest to the paper's (0.12, 0.0173)
    assert cal.params == FusionParams(theta=0.03, lam=0.01)
    # data that cannot tell settings apart keep the prior
    flat = calibrate(np.array([[0.9, 0.1]]), np.zeros((1, 2)), np.array([0]))
    assert flat.params.theta == pytest.approx(0.12) and flat.params.lam == pytest.approx(0.0173, rel=0.2)
    assert cal.grid_accuracy.shape == (4, 3)
    with pytest.raises(ValueError, match="one label per detection"):
        calibrate(s, L, np.array([0]))


def test_bad_pools_are_clear_errors():
    with pytest.raises(ValueError, match="no classes deployed"):
        appearance_scores(np.ones((1, 2)), [])
    with pytest.raises(ValueError, match="support pool 0"):
        appearance_scores(np.ones((1, 2)), [np.zeros((0, 2))])


# ---------------------------------------------------------------- decisive size (ours; off = paper)
def _gear_profiles():
    """gear_a about 46 mm x 40 mm across, gear_b about 61 mm x 53 mm (sigma at the floor)."""
    return [SizeProfile.from_extents(np.array([[0.046, 0.040]])),
            SizeProfile.from_extents(np.array([[0.061, 0.053]]))]


def _measured(major, minor):
    return Measurement(major, minor, True, "", 500)


def test_decisive_size_overrules_a_confident_appearance_the_paper_formula_keeps():
    s = np.array([0.90, 0.02])                       # gear_a looks right, gear_b's score near zero
    meas = _measured(0.0615, 0.0535)                 # ... but it measures as gear_b: ~4.9 sigma off gear_a
    z = _gear_profiles()[0].z_score(0.0615, 0.0535)
    assert 4.5 < z < 5.5
    paper = decide(s, _gear_profiles(), meas, FusionParams(theta=0.56, lam=0.0251))
    assert paper.index == 0 and not paper.ruled_out.any()        # lambda * L ~ 0.3 < the 0.88 gap
    rule = decide(s, _gear_profiles(), meas, FusionParams(theta=0.56, lam=0.0251, rule_out_z=4.0))
    assert rule.index == 1 and rule.ruled_out.tolist() == [True, False]
    np.testing.assert_allclose(rule.fused_scores, paper.fused_scores)   # scores stay the paper's
    # the threshold is a strict bound on the chosen class's z: just above z it keeps gear_a
    assert decide(s, _gear_profiles(), meas, FusionParams(0.56, 0.0251, rule_out_z=z + 1e-6)).index == 0


def test_decisive_size_needs_a_reliable_size_and_never_rules_out_every_class():
    s = np.array([0.90, 0.02])
    p = FusionParams(theta=0.56, lam=0.0251, rule_out_z=4.0)
    unreliable = Measurement(None, None, False, "no valid depth", 0)
    assert decide(s, _gear_profiles(), unreliable, p).index == 0
    huge = _measured(0.20, 0.18)                     # fits neither gear: nothing is ruled out
    d = decide(s, _gear_profiles(), huge, p)
    assert d.index == 0 and not d.ruled_out.any()
    # a class without a size profile makes size unusable for all: appearance decides
    assert decide(s, [_gear_profiles()[0], None], _measured(0.0615, 0.0535), p).index == 0


def test_fusion_params_round_trip_and_old_manifests_read_as_paper_formula():
    p = FusionParams(0.3, 0.02, rule_out_z=4.5)
    assert FusionParams.from_dict(p.to_dict()) == p
    assert FusionParams.from_dict({"theta": 0.3, "lambda": 0.02}).rule_out_z is None
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="rule_out_z"):
            FusionParams(0.3, 0.02, rule_out_z=bad)

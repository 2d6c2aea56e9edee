"""The cell's sure / not-sure verdict (cell/selection.py) on hand-made recognitions: each
refusal names its reason, and the decisive-size rule's candidates are what the floors weigh."""
import numpy as np
import pytest

from cell.selection import judge, posterior
from perception.geometry import Measurement
from perception.recognizer import Recognition
from perception.size_profile import SizeProfile

NAMES = ("screw_b", "screw_d", "screw_e")
PROFILES = {"screw_b": SizeProfile.from_extents(np.array([[0.061, 0.0137]])),
            "screw_d": SizeProfile.from_extents(np.array([[0.073, 0.0165]])),
            "screw_e": SizeProfile.from_extents(np.array([[0.087, 0.0208]]))}


def _rec(choice, scores, appearance, extents=(0.073, 0.0165), ruled_out=(), fused=True):
    meas = Measurement(*extents, True, "", 400) if extents else Measurement(None, None, False, "no depth", 0)
    return Recognition(box=np.zeros(4), mask=np.zeros((4, 4), bool), detected_coarse="screw", detection_score=1.0,
                       fine_class=choice, coarse_label="screw", scores=dict(zip(NAMES, scores)),
                       appearance=dict(zip(NAMES, appearance)), margin=0.1, fused=fused, measurement=meas,
                       ruled_out=tuple(ruled_out))


def _judge(rec, **kw):
    kw.setdefault("max_size_joint_z", 2.1)
    return judge([rec], 0.02, 0.8, PROFILES, 3.0, **kw)[0]


def test_a_clear_recognition_is_sure():
    j = _judge(_rec("screw_d", (0.2, 0.95, 0.5), (0.2, 0.95, 0.5)), max_appearance_gap=0.4)
    assert j.sure and j.why_not == ""


def test_posterior_and_margin_are_over_the_classes_the_size_left():
    # screw_e scores higher but the size ruled it out: the choice is screw_d, and screw_e does not
    # count against its posterior
    rec = _rec("screw_d", (0.2, 0.90, 0.93), (0.2, 0.90, 0.93), ruled_out=("screw_e",))
    assert posterior(rec) > 0.99
    assert _judge(rec, max_appearance_gap=0.4).sure
    same_without_rule = _rec("screw_d", (0.2, 0.90, 0.93), (0.2, 0.90, 0.93))
    assert posterior(same_without_rule) < 0.5


def test_size_that_overrules_a_confident_appearance_is_not_sure():
    # measured 57 x 12 mm (a half-lost black screw_d): the rule left only screw_b, which looks nothing like it
    rec = _rec("screw_b", (0.32, -0.59, -0.6), (0.32, 0.95, 0.6), extents=(0.0605, 0.0137),
               ruled_out=("screw_d", "screw_e"))
    j = _judge(rec, max_appearance_gap=0.4)
    assert not j.sure and "size and appearance disagree" in j.why_not and "looks like screw_d" in j.why_not
    assert _judge(rec, max_appearance_gap=0.7).sure          # a gap of 0.63 passes a looser ceiling


@pytest.mark.parametrize("scores, extents, fused, reason", [
    ((0.50, 0.51, 0.2), (0.073, 0.0165), True, "score margin"),
    ((0.30, 0.45, 0.2), (0.073, 0.0165), True, "posterior"),
    ((0.2, 0.95, 0.5), None, True, "size evidence needed but unreliable"),
    ((0.2, 0.95, 0.5), (0.110, 0.025), False, "sigma from screw_d's profile"),
    # 1.7 sigma short and 1.6 sigma thick: each extent passes the 3-sigma check, together they do not
    ((0.2, 0.95, 0.5), (0.073 * 0.903, 0.0165 * 1.101), True, "over both extents"),
])
def test_each_floor_refuses_with_its_reason(scores, extents, fused, reason):
    j = _judge(_rec("screw_d", scores, scores, extents=extents, fused=fused), max_appearance_gap=0.4)
    assert not j.sure and reason in j.why_not


def test_joint_size_check_passes_a_part_off_on_one_extent_only():
    j = _judge(_rec("screw_d", (0.2, 0.95, 0.5), (0.2, 0.95, 0.5), extents=(0.073 * 0.903, 0.0165)),
               max_appearance_gap=0.4)
    assert j.sure                                       # 1.7 sigma on one extent alone

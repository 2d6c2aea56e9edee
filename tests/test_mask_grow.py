"""Colour growth of depth masks (perception/mask_grow.py) and the split of touching parts
(perception/split_touching.py) on analytic scenes with known truth:
a flange below the height threshold is recovered, a shadow (same chromaticity, darker) and a
neighbouring part are not taken, and a dark part's rim without depth is recovered."""
import cv2
import numpy as np
import pytest

from perception.frames import RGBDFrame
from perception.mask_grow import ColourGrowParams, chromaticity, grow_mask
from perception.segment_depth import DepthSegmenter, DepthSegmenterParams
from perception.split_touching import SplitParams
from perception.synth import SynthPart, default_intrinsics, look_down_pose, render_scene
from sim.d455 import DepthNoiseModel, d455_intrinsics

K = default_intrinsics(640, 480)
TABLE = (170, 150, 118)     # beige, like the workcell table


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _frame(parts, **kw):
    frame, ids = render_scene(K, look_down_pose(0.55), parts, table_rgb=TABLE, depth_noise_m=0.0004,
                              rng=np.random.default_rng(0), **kw)
    return frame, ids


def _segment(frame, grow):
    return DepthSegmenter(DepthSegmenterParams(colour_grow=ColourGrowParams() if grow else None)).segment(frame)


def test_flange_below_the_height_threshold_is_recovered_by_colour():
    red = (200, 35, 35)
    parts = [SynthPart("box", (0.046, 0.046, 0.0015), rgb=red),          # flange, 1.5 mm < 3 mm threshold
             SynthPart("box", (0.030, 0.030, 0.012), rgb=red)]           # hex body
    frame, ids = _frame(parts)
    truth = ids >= 1
    without = _segment(frame, grow=False)
    with_grow = _segment(frame, grow=True)
    assert len(without) == 1 and len(with_grow) == 1
    assert _iou(without[0].mask, truth) < 0.5                 # depth alone keeps only the body
    assert _iou(with_grow[0].mask, truth) > 0.93


def test_a_shadow_on_the_table_is_not_grown_into():
    parts = [SynthPart("box", (0.030, 0.030, 0.012), xy=(0.0, 0.0), rgb=(40, 90, 200))]
    frame, ids = _frame(parts)
    rgb = frame.rgb.copy()
    ys, xs = np.nonzero(ids == 1)
    shadow = np.zeros(ids.shape, bool)
    shadow[ys.min():ys.max() + 1, xs.max() + 1:xs.max() + 25] = True      # a cast shadow right of the part
    rgb[shadow] = (rgb[shadow] * 0.3).astype(np.uint8)                    # darker, same chromaticity
    dets = _segment(RGBDFrame(rgb, frame.depth, frame.intrinsics), grow=True)
    assert len(dets) == 1
    assert (dets[0].mask & shadow).sum() < 0.05 * shadow.sum()
    assert _iou(dets[0].mask, ids == 1) > 0.93


def test_dark_part_without_depth_on_its_rim_is_recovered():
    black = (28, 28, 30)
    parts = [SynthPart("box", (0.060, 0.020, 0.016), rgb=black)]
    frame, ids = _frame(parts)
    body = ids == 1
    inner = cv2.erode(body.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    depth = np.where(body & ~inner, 0.0, frame.depth).astype(np.float32)   # dropout on a 4 px rim
    dropped = RGBDFrame(frame.rgb, depth, frame.intrinsics)
    assert _iou(_segment(dropped, grow=False)[0].mask, body) < 0.8
    assert _iou(_segment(dropped, grow=True)[0].mask, body) > 0.93


def test_touching_parts_stay_apart():
    parts = [SynthPart("box", (0.030, 0.030, 0.012), xy=(-0.0155, 0.0), rgb=(200, 35, 35)),
             SynthPart("box", (0.030, 0.030, 0.012), xy=(0.0155, 0.0), rgb=(40, 90, 200))]
    frame, ids = _frame(parts)
    # the two bodies touch across a 1 mm gap; the depth segmenter may split them by height only
    # at the gap, so grow each truth mask directly against the other
    a, b = ids == 1, ids == 2
    a_core = cv2.erode(a.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    grown = grow_mask(frame.rgb, frame.depth, a_core, b, K)
    assert not (grown & b).any()
    assert _iou(grown, a) > 0.9


def test_chromaticity_ignores_brightness_and_bad_surround_leaves_mask():
    c = chromaticity(np.array([[[200, 100, 50], [100, 50, 25]]], np.uint8))
    np.testing.assert_allclose(c[0, 0], c[0, 1], atol=0.01)
    m = np.zeros(K.shape, bool)
    m[100:110, 100:110] = True
    everything_else = ~m                                   # no surface to sample around it
    rgb = np.full(K.shape + (3,), 120, np.uint8)
    depth = np.full(K.shape, 0.5, np.float32)
    np.testing.assert_array_equal(grow_mask(rgb, depth, m, everything_else, K), m)
    with pytest.raises(TypeError):
        ColourGrowParams(nonsense=1)


# ---------------------------------------------------------------- touching parts (split_touching.py)
def _cyl_disc(xy, r, rgb):
    """A flat disc-like box stand-in: a short square prism turned 45 deg reads as a convex blob."""
    return SynthPart("box", (2 * r, 2 * r, 0.010), xy=xy, yaw=0.785, rgb=rgb)


@pytest.mark.parametrize("colours", [((200, 35, 35), (40, 90, 200)), ((200, 35, 35), (200, 35, 35))])
def test_two_touching_parts_are_split_one_part_is_not(colours):
    # two 30 mm squares turned 45 deg touch corner to corner: one depth component, a narrow neck
    parts = [_cyl_disc((-0.0212, 0.0), 0.015, colours[0]), _cyl_disc((0.0212, 0.0), 0.015, colours[1])]
    frame, ids = _frame(parts)
    assert len(DepthSegmenter(DepthSegmenterParams(split=None, colour_grow=None)).segment(frame)) == 1
    dets = _segment(frame, grow=True)
    assert len(dets) == 2
    for i in (1, 2):
        assert max(_iou(d.mask, ids == i) for d in dets) > 0.9


def test_a_lying_screw_head_and_shaft_stay_one_part():
    head = SynthPart("box", (0.012, 0.024, 0.020), xy=(-0.035, 0.0), rgb=(150, 150, 155))
    shaft = SynthPart("cylinder", (0.060, 0.008), xy=(0.0, 0.0), rgb=(150, 150, 155))
    frame, ids = _frame([head, shaft])
    dets = _segment(frame, grow=True)
    assert len(dets) == 1 and _iou(dets[0].mask, ids >= 1) > 0.9


def _screw_cracked_by_its_heads_shadow(head_rgb, shaft_rgb):
    """A lying screw whose taller head hides a 1 px column of the shaft beside it from the right
    imager (the D455's occlusion shadow, sim/d455.py): a crack across the depth component."""
    K720 = d455_intrinsics(1280, 720)
    head = SynthPart("box", (0.012, 0.030, 0.024), xy=(0.035, 0.0), rgb=head_rgb)
    shaft = SynthPart("cylinder", (0.060, 0.008), xy=(0.0, 0.0), rgb=shaft_rgb)
    frame, ids = render_scene(K720, look_down_pose(0.6), [head, shaft], table_rgb=TABLE, depth_noise_m=0.0004,
                              rng=np.random.default_rng(0))
    shadow = DepthNoiseModel().occlusion_shadow(frame.depth)
    assert (shadow & (ids == 2)).any(axis=1)[(ids == 2).any(axis=1)].mean() > 0.8   # it crosses the shaft
    frame.depth[shadow] = 0.0
    return frame, ids


def test_a_lying_screw_cracked_by_its_heads_stereo_shadow_stays_one_part():
    # the neck erosion widens the crack into a cut however wide the shaft is (tune scene 1118's screw_i)
    grey = (150, 150, 155)
    frame, ids = _screw_cracked_by_its_heads_shadow(grey, grey)
    dets = _segment(frame, grow=False)
    assert len(dets) == 1, [int(d.mask.sum()) for d in dets]
    assert _iou(dets[0].mask, ids >= 1) > 0.9


def test_a_shadow_between_two_colours_stays_a_cut():
    # the same crack between a red part and a blue one is two parts touching (the colour split is
    # off, so only the crack rule decides)
    frame, ids = _screw_cracked_by_its_heads_shadow((200, 35, 35), (40, 90, 200))
    seg = DepthSegmenter(DepthSegmenterParams(colour_grow=None, split=SplitParams(colour_split=False)))
    dets = seg.segment(frame)
    assert len(dets) == 2
    for i in (1, 2):
        assert max(_iou(d.mask, ids == i) for d in dets) > 0.8


def _black_screw_with_dropout_at_the_head():
    """A black lying screw (24 mm head, 12 mm shaft) whose shaft's two long edges return no
    depth for the first 12 mm next to the head, as the D455 does on black PLA: the depth mask
    narrows to a neck there, and the neck is what the touching-part split cuts at."""
    black = (28, 28, 30)
    head = SynthPart("box", (0.012, 0.024, 0.020), xy=(-0.041, 0.0), rgb=black)
    shaft = SynthPart("cylinder", (0.070, 0.006), xy=(0.0, 0.0), rgb=black)
    frame, ids = _frame([head, shaft])
    rows, cols = np.nonzero(ids == 2)
    edge = (rows <= rows.min() + 1) | (rows >= rows.max() - 1)
    near_head = cols < cols.min() + 0.012 * K.fx / 0.55
    frame.depth[rows[edge & near_head], cols[edge & near_head]] = 0.0
    return frame, ids


def test_a_black_screw_with_depth_dropout_at_its_neck_is_not_cut_in_two():
    frame, ids = _black_screw_with_dropout_at_the_head()
    dets = _segment(frame, grow=False)
    assert len(dets) == 1, [int(d.mask.sum()) for d in dets]
    assert _iou(dets[0].mask, ids >= 1) > 0.85


def test_a_split_keeps_every_pixel_of_the_component():
    # two touching squares of one colour: the watershed's background marker must not take the
    # component's own pixels (they belong to one of the two parts)
    parts = [_cyl_disc((-0.0212, 0.0), 0.015, (30, 30, 32)), _cyl_disc((0.0212, 0.0), 0.015, (30, 30, 32))]
    frame, ids = _frame(parts)
    whole = DepthSegmenter(DepthSegmenterParams(split=None, colour_grow=None)).segment(frame)
    dets = DepthSegmenter(DepthSegmenterParams(colour_grow=None)).segment(frame)
    assert len(whole) == 1 and len(dets) == 2
    assert (dets[0].mask | dets[1].mask).sum() == whole[0].mask.sum()
    assert not (dets[0].mask & dets[1].mask).any()


@pytest.mark.parametrize("colour_split", [True, False])
def test_two_parts_touching_flat_to_flat_are_split_by_colour(colour_split):
    # two 30 mm squares side by side share a whole edge: no neck, so only colour tells them apart
    parts = [SynthPart("box", (0.030, 0.030, 0.010), xy=(-0.015, 0.0), rgb=(200, 35, 35)),
             SynthPart("box", (0.030, 0.030, 0.010), xy=(0.015, 0.0), rgb=(40, 90, 200))]
    frame, ids = _frame(parts)
    seg = DepthSegmenter(DepthSegmenterParams(colour_grow=None, split=SplitParams(colour_split=colour_split)))
    dets = seg.segment(frame)
    if not colour_split:
        assert len(dets) == 1                       # the neck split alone cannot see this contact
        return
    assert len(dets) == 2
    for i in (1, 2):
        assert max(_iou(d.mask, ids == i) for d in dets) > 0.9


def test_one_colour_is_never_split_by_colour():
    # a grey lying cylinder is shaded from lit top to dark flanks; chromaticity does not change
    frame, ids = _frame([SynthPart("cylinder", (0.060, 0.010), xy=(0.0, 0.0), rgb=(140, 143, 150))])
    dets = DepthSegmenter(DepthSegmenterParams(colour_grow=None)).segment(frame)
    assert len(dets) == 1 and _iou(dets[0].mask, ids == 1) > 0.9


def test_three_touching_parts_of_two_colours_are_three_parts():
    # red | green | red in a row, flat to flat: one colour cluster is two separate regions
    red, green = (200, 35, 35), (50, 150, 70)
    parts = [SynthPart("box", (0.030, 0.030, 0.010), xy=(x, 0.0), rgb=c)
             for x, c in ((-0.030, red), (0.0, green), (0.030, red))]
    frame, ids = _frame(parts)
    dets = DepthSegmenter(DepthSegmenterParams(colour_grow=None)).segment(frame)
    assert len(dets) == 3
    for i in (1, 2, 3):
        assert max(_iou(d.mask, ids == i) for d in dets) > 0.9

"""Annotated captures an operator can read (cell/annotation.py) and the board PNG's scale bar
(calib/board_print.py): labels of a crowded scene never overlap, the legend and the target's
crosshair are drawn where they belong, text is tall enough at 1280 x 720 (and in the video's
inset), the target's size is told against its class profile, and the PNG carries a true 100 mm bar."""
import itertools
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from calib.board_print import SCALE_BAR_MM, board_image, render_board_png
from calib.target import BoardSpec
from cell.annotation import (LEGEND, POINT_BGR, SURE_BGR, TARGET, TARGET_BGR, TargetMark, annotate, layout,
                             focus_region, legend_rect, place_labels, size_line, target_mark, text_style)
from cell.selection import Judgement
from perception.frames import Intrinsics
from perception.geometry import Measurement
from perception.recognizer import Recognition
from perception.size_profile import SizeProfile

W, H = 1280, 720
GREY = 128


def _judgement(index: int, box, cls: str = "nut_a", sure: bool = True, posterior: float = 0.97,
               extents=(0.0213, 0.0081), fused: bool = True) -> Judgement:
    meas = Measurement(*extents, True, "", 400) if extents else Measurement(None, None, False, "no depth", 0)
    rec = Recognition(box=np.array(box, float), mask=np.zeros((4, 4), bool), detected_coarse="nut", detection_score=1.0,
                      fine_class=cls, coarse_label="nut", scores={cls: 0.9}, appearance={cls: 0.9}, margin=0.1,
                      fused=fused, measurement=meas)
    return Judgement(index, rec, 0.5, posterior, sure)


def _crowded() -> list[Judgement]:
    """A 4 x 4 cluster of 40 x 30 px parts 4 px apart near the top-left: every label's default
    spot (just above its box) is on a neighbour's box or label, and the legend is close by."""
    return [_judgement(4 * r + c, (300 + 44 * c, 170 + 34 * r, 340 + 44 * c, 200 + 34 * r), sure=(r + c) % 3 != 0)
            for r, c in itertools.product(range(4), range(4))]


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _grey(w: int = W, h: int = H) -> np.ndarray:
    return np.full((h, w, 3), GREY, np.uint8)


def test_labels_of_a_crowded_scene_overlap_neither_each_other_nor_the_legend():
    judgements = _crowded()
    mark = TargetMark((320.0, 185.0), ("21.3 x 8.1 mm (profile 21.0 +/- 0.6 x 8.0 +/- 0.3)",
                                       "pointing error 0.42 mm (sim truth)"))
    labels = layout(judgements, 5, mark, TARGET, (W, H))
    rects = [lab.rect for lab in labels]
    assert len(rects) == 16
    # the scene is crowded: labels where the old code put them (just above the box) would overlap
    sizes = [(r[2] - r[0], r[3] - r[1]) for r in rects]
    naive = [(lab.box[0], lab.box[1] - h, lab.box[0] + w, lab.box[1]) for lab, (w, h) in zip(labels, sizes)]
    assert any(_overlap(a, b) for a, b in itertools.combinations(naive, 2))
    for a, b in itertools.combinations(rects, 2):
        assert not _overlap(a, b), (a, b)
    legend = legend_rect((W, H), text_style(H))
    for r in rects:
        assert 0 <= r[0] < r[2] <= W and 0 <= r[1] < r[3] <= H
        assert not _overlap(r, legend)
    assert labels[0].lines[0] == "nut_a 0.97 +size" and labels[0].colour == TARGET_BGR   # the target is placed first
    assert labels[0].lines[1:] == mark.lines


def test_place_labels_in_an_image_too_small_still_places_every_label_inside_it():
    rects = place_labels([(0, 0, 10, 10)] * 3, [(60, 40), (60, 40), (200, 40)], (130, 80))
    assert len(rects) == 3 and all(0 <= r[0] < r[2] <= 130 and 0 <= r[1] < r[3] <= 80 for r in rects)
    assert not _overlap(rects[0], rects[1])          # the second still finds the free half
    assert rects[2][2] - rects[2][0] == 130          # the third, wider than the image, is cut to it


def test_legend_and_target_crosshair_are_drawn_where_they_belong():
    j = _judgement(0, (560, 330, 720, 470))
    img = annotate(_grey(), [j], 0, TargetMark((640.0, 400.0), ("21.3 x 8.1 mm",)))
    st = text_style(H)
    for k, (_, colour, symbol) in enumerate(LEGEND):
        if symbol == "box":         # each colour swatch, in its row of the legend
            y = st.pad + k * st.line_px + st.cap_px // 2
            assert tuple(img[y, st.pad + st.cap_px // 2]) == colour
    arm = st.cap_px * 2 // 3                                         # px from the point, on the crosshair's arms
    assert tuple(img[400, 640 + arm]) == POINT_BGR and tuple(img[400 - arm, 640]) == POINT_BGR
    assert tuple(img[400, 640]) == (GREY,) * 3                      # an open centre: the point stays visible
    assert tuple(img[330, 640]) == TARGET_BGR                       # the target's box in the target colour
    no_mark = annotate(_grey(), [j], 0)
    assert tuple(no_mark[400, 640 + arm]) == (GREY,) * 3
    no_legend = annotate(_grey(), [j], 0, legend=False)
    assert tuple(no_legend[st.pad + st.cap_px // 2, st.pad + st.cap_px // 2]) == (GREY,) * 3


def _text_rows(img: np.ndarray, rect, colour) -> int:
    """Rows of `rect`'s first text line holding pixels of `colour` (the text, not its outline)."""
    roi = img[rect[1]:rect[3], rect[0]:rect[2]].astype(int)
    hit = np.all(np.abs(roi - np.array(colour)) <= 40, axis=2)
    rows = np.nonzero(hit.any(axis=1))[0]
    return int(rows.max() - rows.min() + 1)


@pytest.mark.parametrize("size, min_px", [((W, H), 12), ((640, 360), 9)])
def test_label_text_is_tall_enough_to_read(size, min_px):
    # "M8 0.97": capitals and digits only, so the text's height is its capital height
    j = _judgement(0, (1000, 500, 1100, 560), cls="M8", fused=False)
    img = annotate(_grey(), [j], None, size=size)
    rect = layout([j], None, None, TARGET, size, (0.0, 0.0, size[0] / W))[0].rect
    assert _text_rows(img, rect, SURE_BGR) >= min_px


def test_target_mark_projects_the_point_and_tells_size_against_the_profile():
    intr = Intrinsics(fx=900.0, fy=900.0, cx=639.5, cy=359.5, width=W, height=H)
    T_base_cam = np.eye(4)
    T_base_cam[:3, 3] = (0.1, 0.0, 0.0)                # camera 0.1 m along base x, looking along base z
    profile = SizeProfile(float(np.log(0.021)), 0.6 / 21.0, float(np.log(0.008)), 0.3 / 8.0, 10)
    rec = _judgement(0, (0, 0, 1, 1)).recognition
    mark = target_mark(np.array([0.15, 0.02, 0.5]), T_base_cam, intr, rec, profile, 0.4217)
    assert mark.point_px == pytest.approx((639.5 + 900 * 0.05 / 0.5, 359.5 + 900 * 0.02 / 0.5))
    assert mark.lines == ("21.3 x 8.1 mm (profile 21.0 +/- 0.6 x 8.0 +/- 0.3)", "pointing error 0.42 mm (sim truth)")
    behind = target_mark(np.array([0.15, 0.02, -0.5]), T_base_cam, intr, rec, None)
    assert behind.point_px is None and behind.lines == ("21.3 x 8.1 mm (no profile)",)
    assert size_line(_judgement(0, (0, 0, 1, 1), extents=None).recognition, profile) == "size: no depth"


def _longest_run(row: np.ndarray) -> tuple[int, int]:
    """(start, length) of the longest run of True in a boolean row."""
    edges = np.flatnonzero(np.diff(np.r_[0, row.astype(np.int8), 0]))
    starts, ends = edges[::2], edges[1::2]
    if len(starts) == 0:
        return 0, 0
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k] - starts[k])


def test_board_png_has_a_true_100_mm_scale_bar_and_caption_below_the_board(tmp_path):
    spec = BoardSpec()
    img = np.asarray(Image.open(render_board_png(spec, tmp_path / "board.png", dpi=300)))
    px_per_square = round(spec.square_m * 1000 / 25.4 * 300)
    px_per_mm = px_per_square / (spec.square_m * 1000)
    board = board_image(spec, px_per_square)
    assert np.array_equal(img[:board.shape[0], :board.shape[1]], board)     # the board itself is untouched
    strip = img[board.shape[0]:] < 128                                       # dark pixels below the board
    runs = [_longest_run(row) for row in strip]
    bar_row = int(np.argmax([n for _, n in runs]))
    start, length = runs[bar_row]
    assert length / px_per_mm == pytest.approx(SCALE_BAR_MM, abs=1.0)       # one unbroken line: 100 mm + its caps
    above = strip[bar_row - int(round(2 * px_per_mm)), start:start + length + 1]   # 2 mm up: only the 3 mm ticks
    ticks = np.flatnonzero(np.diff(np.r_[0, above.astype(np.int8)]) == 1)
    assert len(ticks) == 3 and (ticks[-1] - ticks[0]) / px_per_mm == pytest.approx(SCALE_BAR_MM, abs=0.2)
    assert strip[bar_row + int(3 * px_per_mm):].sum() > 1000                  # caption text below the bar


def test_video_inset_shows_the_parts_region_unshrunk_with_the_crosshair_moved_along():
    judgements = [_judgement(0, (600, 300, 640, 340)), _judgement(1, (700, 380, 760, 420), sure=False)]
    region = focus_region(judgements, (W, H), (640, 360))
    x0, y0, x1, y1 = region
    assert (x1 - x0, y1 - y0) == (640, 360)                      # 1:1 pixels: labels keep their height
    assert x0 <= 600 and y0 <= 300 and x1 >= 760 and y1 >= 420 and 0 <= x0 and x1 <= W and 0 <= y0 and y1 <= H
    img = annotate(_grey(), judgements, 0, TargetMark((620.0, 320.0)), size=(640, 360), region=region, legend=False)
    st = text_style(360)
    u, v = 620 - x0, 320 - y0
    assert img[v, u + st.cap_px * 2 // 3].min() > 200 and tuple(img[v, u]) == (GREY,) * 3   # a 1 px white arm
    assert focus_region(judgements, (W, H), (640, 360), margin=5.0)[2] - focus_region(
        judgements, (W, H), (640, 360), margin=5.0)[0] == W        # a wide spread shows the whole capture width


def test_a_video_frame_carries_the_legend_and_an_unshrunk_inset_with_the_target_marked(tmp_path):
    from cell.video import SceneRecorder

    intr = Intrinsics(fx=900.0, fy=900.0, cx=639.5, cy=359.5, width=W, height=H)
    j = _judgement(0, (600, 300, 640, 340))
    p_cam = np.array([(620 - 639.5) * 0.5 / 900, (320 - 359.5) * 0.5 / 900, 0.5])     # seen at pixel (620, 320)
    cycle = SimpleNamespace(index=1, target=j, judgements=[j], frame=SimpleNamespace(rgb=_grey(), intrinsics=intr),
                            T_base_flange=np.eye(4), p_base=p_cam, pointing_error_mm=0.4)
    recognizer = SimpleNamespace(class_names=["nut_a"], profiles=[SizeProfile(np.log(0.021), 0.03, np.log(0.008), 0.04, 5)])
    video = SceneRecorder(tmp_path / "v.mp4")
    video._runner = SimpleNamespace(state=SimpleNamespace(value="HOVER"), _cycle=cycle,
                                    dev=SimpleNamespace(T_flange_cam=np.eye(4), recognizer=recognizer))
    img = video.frame(np.zeros((540, 960, 3), np.uint8), *video._overlay())
    video.close()
    assert img.shape == (H, W, 3)
    st = text_style(H)
    assert tuple(img[st.pad + st.cap_px // 2, st.pad + st.cap_px // 2]) == TARGET_BGR    # the legend, top left
    inset = img[H // 2:, W // 2:]
    x0, y0, _, _ = focus_region([j], (W, H), (W // 2, H // 2))
    arm = text_style(H // 2).cap_px * 2 // 3
    assert inset[320 - y0, 620 - x0 + arm].min() > 200                                   # the crosshair, 1:1
    assert tuple(inset[300 - y0, 620 - x0]) == TARGET_BGR                                 # the target's box

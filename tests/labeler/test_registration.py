"""Registration to the background frame: where a full tote leaves the pixel correlations
too little, the edges of the surfaces whose depth did not change say whether the warp is
right (labeler.registration.edge_peak)."""

from __future__ import annotations

import cv2
import numpy as np

from benchmarks.real_pair import (
    ARC,
    BACKGROUND,
    DEPTH_SCALE,
    OBJECT,
    Framing,
    background_off,
    shadow_below,
)
from datasets.session import Session
from labeler.depth_noise import unchanged_depth
from labeler.registration import edge_peak, gray

EYE = np.eye(2, 3, dtype=np.float32)


def _peak(frame, background):
    same = unchanged_depth(frame.depth, background.depth)
    assert same is not None
    return edge_peak(gray(frame.color), gray(background.color), EYE, same)


def test_edges_line_up_with_the_background_of_the_same_view_only(sim_session_master):
    """Every object frame of the simulated session against every view's background frame
    (12-27 cm apart): the edges confirm the arm's pose for its own view's alone."""
    s = Session.open(sim_session_master)
    views = sorted({c.view for c in s.object_captures()})
    backgrounds = {v: s.read_frame(s.background(v)) for v in views}
    for c in s.object_captures():
        frame = s.read_frame(c)
        for v, background in backgrounds.items():
            peak = _peak(frame, background)
            assert peak.confirmed == (v == c.view), (c.view, v, peak)
            if v == c.view:
                assert peak.at_warp > 0.9 and peak.best_shift_px == (0.0, 0.0)
            else:
                assert peak.at_warp < 0.2


def _arc_pair(edit=None):
    """The real ARC pair's (frame, background) grey images and depths (m), edited."""
    out = []
    for src in (OBJECT, BACKGROUND):
        color = cv2.imread(str(ARC / f"{src}.color.png"))
        depth = cv2.imread(str(ARC / f"{src}.depth.png"), cv2.IMREAD_UNCHANGED)
        if edit is not None:
            color, depth = edit(src, color, depth)
        out.append((cv2.cvtColor(color, cv2.COLOR_BGR2GRAY), depth * np.float32(DEPTH_SCALE)))
    return out


def test_edges_of_the_real_pair_line_up_at_no_warp_in_narrower_columns():
    """The real pair cut to the columns where the pixel correlations fell to 0.56-0.73 (the
    frame was rejected for its registration): the edges still peak at the arm's pose."""
    (fg, fd), (bg, bd) = _arc_pair()
    for cols in ((80, 560), (100, 640)):
        cut = Framing("", cols=cols)
        peak = edge_peak(
            cut.frame(fg), cut.frame(bg), EYE, unchanged_depth(cut.frame(fd), cut.frame(bd))
        )
        assert peak is not None and peak.confirmed, (cols, peak)


def test_edges_find_a_background_taken_two_pixels_off():
    """The background frame 2 px right (and 1 px down) of the frame's viewpoint: the edges
    do not line up at no warp, they do 2 px to the right."""
    (fg, fd), (bg, bd) = _arc_pair(background_off)
    peak = edge_peak(fg, bg, EYE, unchanged_depth(fd, bd))
    assert peak is not None and not peak.confirmed
    assert peak.best_shift_px[0] == 2.0 and peak.at_warp < peak.elsewhere


def test_a_shadow_over_half_the_frame_keeps_its_registration():
    """The frame's lower half in a shadow (0.6 of the light): ECC's correlation (0.52) and
    the fit over the unchanged surfaces (0.68) fall, the edges still line up at no warp, so
    the registration counts in full. The fit stood at 0.68, the quality's registration
    factor at 0.61, and the frame was rejected."""
    from labeler.config import LabelerConfig
    from labeler.registration import register
    from robot_io.types import Intrinsics, RGBDFrame

    cfg = LabelerConfig()
    K = Intrinsics(640, 480, 615.0, 615.0, 319.5, 239.5)
    frames = []
    for src in (OBJECT, BACKGROUND):
        color = cv2.imread(str(ARC / f"{src}.color.png"))
        depth = cv2.imread(str(ARC / f"{src}.depth.png"), cv2.IMREAD_UNCHANGED)
        color, depth = shadow_below(src, color, depth)
        rgb = cv2.cvtColor(color, cv2.COLOR_BGR2RGB)
        frames.append(RGBDFrame(rgb, depth * np.float32(DEPTH_SCALE), K, np.eye(4)))
    warp, fit, ok, note = register(frames[0], frames[1], cfg)
    assert ok and np.array_equal(warp, EYE)
    assert fit == cfg.quality.registration_full, note
    assert "edges" in note, note

"""Round consensus: a view's missing evidence filled by the round's other views, and the
labels run around it (label.json record, marker, resume after a crash mid-consensus)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from datasets.labels import valid_depth_counts
from datasets.png import encode_png, read_png
from datasets.session import Session
from labeler.background import load_background_model
from labeler.config import LabelerConfig
from labeler.consensus import ConsensusView, _close_gaps, round_consensus
from labeler.label import label_frame
from labeler.round_consensus import MARKER, consensus_quality, edge_allowance
from labeler.run import finish_rounds, label_capture, label_session, start_run
from labeler.session_backgrounds import SessionBackgrounds
from robot_io.types import Intrinsics


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _labeled_round(path, name: str):
    """The round of object `name` in a session, labeled view by view: (session, model,
    views, truth)."""
    s = Session.open(path)
    cfg = LabelerConfig()
    model = load_background_model(s, cfg)
    views, truth = [], []
    for c in s.object_captures():
        if s.round_info(c.pass_name)["objects"][0]["name"] != name:
            continue
        frame = s.read_frame(c)
        bg = s.read_frame(s.background(c.view))
        label = label_frame(frame, bg, model, cfg)
        views.append(
            ConsensusView(label.mask > 0, frame.depth, bg.depth, frame.T_world_camera, 1.0, True)
        )
        truth.append(s.read_gt_mask(c) > 0)
    return s, model, views, truth


@pytest.fixture(scope="module")
def envelope_round(sim_session_master):
    """The envelope's round of the shared session."""
    return _labeled_round(sim_session_master, "envelope")


def test_an_edge_on_thin_view_that_lost_half_its_sliver_gets_it_back(envelope_round):
    s, model, views, truth = envelope_round
    cfg = LabelerConfig().consensus
    # the view that sees the envelope most edge-on: the fewest object pixels (still visible)
    seen = [i for i, t in enumerate(truth) if t.sum() >= 100]
    i = min(seen, key=lambda k: truth[k].sum())
    before = [_iou(v.mask, t) for v, t in zip(views, truth, strict=True)]
    assert before[i] > 0.9  # the per-view label itself is good here ...
    damaged = list(views)
    m = views[i].mask
    xs = np.nonzero(m)[1]
    cut = np.median(xs)  # ... so lose its left half, as a rejected per-view label does
    damaged[i] = ConsensusView(
        m & (np.arange(m.shape[1])[None, :] > cut), views[i].depth, views[i].background_depth,
        views[i].T_world_camera, cfg.rejected_weight, False,
    )  # fmt: skip
    lost = _iou(damaged[i].mask, truth[i])
    result = round_consensus(
        damaged, s.intrinsics, np.linalg.inv(model.T_workcell_world), model.keep_box, cfg
    )
    after = [_iou(mk, t) for mk, t in zip(result.masks, truth, strict=True)]
    assert after[i] >= lost + 0.2 and after[i] >= 0.7, (lost, after[i], result.stats[i])
    for k in seen:  # the intact views keep their labels
        if k != i:
            assert after[k] >= before[k] - 0.01, (k, before[k], after[k])
    assert result.stats[i]["added"] > 0 and result.stats[i]["pixels_after"] > lost


@pytest.fixture(scope="module")
def index_cards_round(tmp_path_factory):
    """The index cards' round of a session whose low views see them edge-on (a sliver of
    ~300 px)."""
    from collector.runner import collect_sim_session

    out = tmp_path_factory.mktemp("thin") / "session"
    collect_sim_session(out, objects=["envelope", "index_cards"], rounds=1, grid="five", seed=1)
    return _labeled_round(out, "index_cards")


def test_an_edge_on_thin_view_that_lost_its_whole_sliver_gets_it_back(index_cards_round):
    """A rejected view with an empty mask has no edge band to protect: the sliver the other
    views place there is taken whole, not opened away (opened, it kept 0.41 IoU here)."""
    s, model, views, truth = index_cards_round
    cfg = LabelerConfig().consensus
    seen = [i for i, t in enumerate(truth) if t.sum() >= 100]
    i = min(seen, key=lambda k: truth[k].sum())  # the most edge-on view
    assert truth[i].sum() < 1000
    damaged = list(views)
    damaged[i] = ConsensusView(
        np.zeros_like(views[i].mask), views[i].depth, views[i].background_depth,
        views[i].T_world_camera, cfg.rejected_weight, False,
    )  # fmt: skip
    result = round_consensus(
        damaged, s.intrinsics, np.linalg.inv(model.T_workcell_world), model.keep_box, cfg
    )
    assert _iou(result.masks[i], truth[i]) >= 0.5, result.stats[i]
    assert result.stats[i]["pixels_before"] == 0 and result.stats[i]["added"] > 0


def test_label_records_the_consensus_and_resumes_a_round_cut_off_mid_way(sim_session, monkeypatch):
    cfg = LabelerConfig()
    summary = label_session(sim_session, run="full", config=cfg, overlays=False)
    assert summary.consensus["rounds"] == 2, summary.consensus
    s = Session.open(sim_session)
    for c in s.object_captures():
        folder = s.label_dir("full", c)
        rec = json.loads((folder / "label.json").read_text())
        st = rec["consensus"]
        assert st["ran"] and st["views"] == 5
        assert {"pixels_before", "pixels_after", "agreement"} <= set(st)
        # the valid-depth counts vouch for the mask as labeled
        data = (folder / "mask.png").read_bytes()
        counts = valid_depth_counts(rec, data)
        assert counts is not None, f"{folder}: valid_depth does not match mask.png"
        mask = read_png(folder / "mask.png", "mask")
        want = np.bincount(mask[s.read_frame(c).depth > 0], minlength=256)
        assert np.array_equal(counts[1:], want[1:]), folder  # value 0 is no object
    for p in s.round_passes():
        assert (s.labels_root() / "full" / p / MARKER).is_file()

    # a second run whose consensus dies after rewriting two labels of the first round
    import labeler.label_files as lf

    real = lf.atomic_write_bytes
    calls = {"n": 0}

    def dying(path, data):
        if path.name == "label.json" and b'"pending": true' not in data:  # the consensus's
            calls["n"] += 1
            if calls["n"] == 3:
                raise KeyboardInterrupt  # the process is gone from here on
        real(path, data)

    monkeypatch.setattr(lf, "atomic_write_bytes", dying)
    with pytest.raises(KeyboardInterrupt):
        label_session(sim_session, run="cut", config=cfg, overlays=False)
    monkeypatch.setattr(lf, "atomic_write_bytes", real)
    first = s.round_passes()[0]
    assert not (s.labels_root() / "cut" / first / MARKER).exists()
    written = {
        c.view: json.loads((s.label_dir("cut", c) / "label.json").read_text())
        for c in s.object_captures()
        if c.pass_name == first
    }
    assert sum(r["consensus"]["ran"] for r in written.values()) == 2  # cut off mid-round
    for r in written.values():  # every visible label.json is whole
        assert {"accepted", "quality", "provenance", "consensus"} <= set(r)

    # resume: the rewritten labels are labeled again, the pending ones are current
    bgs = SessionBackgrounds(s, cfg)
    run_dir = start_run(s, "cut", cfg, bgs)
    results = [label_capture(s, c, bgs, cfg, run_dir) for c in s.object_captures()]
    redone = {r.view for r in results if r.pass_name == first and not r.skipped}
    assert redone == {v for v, r in written.items() if r["consensus"]["ran"]}
    done = finish_rounds(s, bgs, cfg, run_dir, results)
    assert done["rounds"] == 2  # the cut round and the one never reached
    for c in s.object_captures():  # the same labels as the uninterrupted run
        a = json.loads((s.label_dir("full", c) / "label.json").read_text())
        b = json.loads((s.label_dir("cut", c) / "label.json").read_text())
        assert a["consensus"] == b["consensus"] and a["quality"] == b["quality"]
        ma = (s.label_dir("full", c) / "mask.png").read_bytes()
        assert ma == (s.label_dir("cut", c) / "mask.png").read_bytes()


def test_a_mask_the_consensus_rewrites_gets_its_valid_depth_counts_anew(sim_session):
    """A weak view that lost its mask is refilled by the round, and label.json's
    valid-depth counts (what a BOP export reads instead of the depth) follow the new mask."""
    from labeler.round_consensus import finish_round

    cfg = LabelerConfig()
    label_session(sim_session, run="r", config=cfg, overlays=False)
    s = Session.open(sim_session)
    c = max(s.captures("round-000"), key=lambda c: (s.read_gt_mask(c) > 0).sum())
    folder = s.label_dir("r", c)
    rec = json.loads((folder / "label.json").read_text())
    rec.update(accepted=False, quality=0.1, reason="low quality: test")
    (folder / "label.json").write_text(json.dumps(rec))
    (folder / "mask.png").write_bytes(
        encode_png(np.zeros_like(read_png(folder / "mask.png", "mask")))
    )
    finish_round(s, "round-000", SessionBackgrounds(s, cfg), cfg, s.labels_root() / "r")
    rec = json.loads((folder / "label.json").read_text())
    assert rec["consensus"]["added"] > 1000, rec["consensus"]
    mask = read_png(folder / "mask.png", "mask")
    counts = valid_depth_counts(rec, (folder / "mask.png").read_bytes())
    assert counts is not None, "label.json's valid_depth was left for the old mask"
    assert counts[1] == int(((mask == 1) & (s.read_frame(c).depth > 0)).sum()) > 1000


def test_no_consensus_keeps_the_per_view_labels(sim_session):
    cfg = LabelerConfig()
    cfg.consensus.enabled = False
    summary = label_session(sim_session, run="off", config=cfg, overlays=False)
    assert "turned off" in summary.consensus["skipped"]
    s = Session.open(sim_session)
    for c in s.object_captures():
        rec = json.loads((s.label_dir("off", c) / "label.json").read_text())
        assert rec["consensus"]["ran"] is False and "turned off" in rec["consensus"]["why"]
    assert not any((s.labels_root() / "off").rglob(MARKER))


def test_the_round_confirms_a_weak_view_and_rejects_one_it_contradicts():
    cfg = LabelerConfig()
    weak = "low quality 0.55 < 0.8: the mask changes a lot with the thresholds (weak evidence)"
    # a view rejected for weak evidence whose mask the other views confirm is accepted
    q, acc, why, _ = consensus_quality(0.55, False, weak, 0.95, cfg)
    assert acc and why is None and q == 0.95
    # ... but not on a lukewarm agreement, nor with almost no evidence of its own
    assert not consensus_quality(0.55, False, weak, 0.85, cfg)[1]
    assert not consensus_quality(0.1, False, weak.replace("0.55", "0.10"), 0.97, cfg)[1]
    # a rejection that is not the quality score's (bad input, an empty mask) stays
    for reason in ("the background frame of this viewpoint is missing", "no object found"):
        q, acc, why, _ = consensus_quality(0.0, False, reason, 0.99, cfg)
        assert not acc and why == reason
    # an accepted view the round disagrees with falls below min_quality, with that reason
    q, acc, why, factor = consensus_quality(1.0, True, None, 0.6, cfg)
    assert not acc and q < cfg.quality.min_quality and "disagree" in why and factor < 0.8
    assert consensus_quality(1.0, True, None, 0.9, cfg)[:3] == (1.0, True, None)


def test_a_round_most_of_whose_views_failed_confirms_none_of_them(envelope_round):
    """Without a consensus to trust (most views rejected) the round judges no view: its
    agreement of 1 (nothing to compare with) must not turn a rejection into an acceptance."""
    s, model, views, truth = envelope_round
    cfg = LabelerConfig()
    weak = [dataclasses.replace(v, accepted=False, weight=cfg.consensus.rejected_weight)
            for v in views]  # fmt: skip
    r = round_consensus(weak, s.intrinsics, np.linalg.inv(model.T_workcell_world),
                        model.keep_box, cfg.consensus)  # fmt: skip
    reason = "low quality 0.60 < 0.8: the mask changes a lot with the thresholds (weak evidence)"
    for st in r.stats:
        assert st["judged"] is False and st["agreement"] == 1.0
        q, acc, why, factor = consensus_quality(
            0.6, False, reason, st["agreement"], cfg, st["judged"]
        )
        assert (q, acc, why, factor) == (0.6, False, reason, 1.0)
    # the same round with its views accepted is judged
    r = round_consensus(views, s.intrinsics, np.linalg.inv(model.T_workcell_world),
                        model.keep_box, cfg.consensus)  # fmt: skip
    assert all(st["judged"] for st, t in zip(r.stats, truth, strict=True) if t.any())


def test_a_small_view_is_not_judged_by_a_pixel_of_outline():
    """A die of 250 px whose outline the projection misses by half a pixel has an IoU near
    0.75; read against what that costs a mask of its size, it agrees. A box of 20,000 px
    with the same IoU does not: half a pixel of outline costs it 1.4 %."""
    cfg = LabelerConfig()
    assert cfg.consensus.edge_px == 0.5
    assert edge_allowance(250, 0.5) == pytest.approx(1 - 2 / 250**0.5)
    assert edge_allowance(20_000, 0.5) > 0.98 and edge_allowance(0, 0.5) == 1.0
    assert edge_allowance(10, 1.0) == 0.5  # never less than half
    q, acc, why, factor = consensus_quality(1.0, True, None, 0.75, cfg, True, 250)
    assert acc and why is None and factor > 0.8
    q, acc, why, factor = consensus_quality(1.0, True, None, 0.75, cfg, True, 20_000)
    assert not acc and "disagree" in why
    # no allowance asked for (edge_px 0): the plain IoU
    plain = dataclasses.replace(cfg, consensus=dataclasses.replace(cfg.consensus, edge_px=0.0))
    assert not consensus_quality(1.0, True, None, 0.75, plain, True, 250)[1]


def test_the_round_does_not_vouch_for_a_mask_too_small_to_tell():
    """A rejected view is confirmed only when half a pixel of outline moves its IoU by less
    than the confirmation's margin (0.1): from 400 px on. An eraser of 163 px that agrees
    at 0.875 (0.99 against its outline allowance) stays rejected; the same agreement on
    a mask of 5,000 px confirms it."""
    from labeler.round_consensus import confirmable

    cfg = LabelerConfig()
    weak = "low quality 0.59 < 0.8: the mask changes a lot with the thresholds (weak evidence)"
    assert not confirmable(399, 0.5, 0.9) and confirmable(400, 0.5, 0.9)
    assert confirmable(0, 0.5, 0.9) and confirmable(10, 0.0, 0.9)  # unknown size, no allowance
    q, acc, why, _ = consensus_quality(0.59, False, weak, 0.875, cfg, True, 163)
    assert not acc and why == weak
    q, acc, why, _ = consensus_quality(0.59, False, weak, 0.95, cfg, True, 5_000)
    assert acc and why is None


def test_the_fast_projection_and_dilation_agree_with_the_plain_ones():
    """The consensus projects through one 3x4 matrix and dilates only around a mask: the same
    pixels as Intrinsics.project (rounded) and a whole-image dilation."""
    import cv2

    from labeler.consensus import _dilated, _project
    from robot_io.types import Intrinsics

    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-0.4, 0.4, (2000, 2)), rng.uniform(-0.1, 1.0, 2000)])
    T = np.eye(4)
    T[:3, 3] = [0.01, -0.02, 0.05]
    pc = pts + T[:3, 3]
    front = pc[:, 2] > 0.02
    for dist in ((0.0,) * 5, (-0.2, 0.05, 0.001, -0.002, 0.0)):  # pinhole, then distorted
        K = Intrinsics(width=64, height=48, fx=60.0, fy=61.0, cx=31.5, cy=24.2, dist=dist)
        idx, uv, z = _project(pts.astype(np.float32), T, K, with_uv=True)
        assert np.allclose(z, pc[:, 2], atol=1e-6)
        want = np.full(len(pts), -1)
        plain = np.floor(K.project(pc[front]) + 0.5).astype(int)
        ok = (plain[:, 0] >= 0) & (plain[:, 0] < 64) & (plain[:, 1] >= 0) & (plain[:, 1] < 48)
        want[np.flatnonzero(front)[ok]] = plain[ok, 1] * 64 + plain[ok, 0]
        assert (idx >= 0).sum() > 500 and (idx == want).mean() > 0.995  # float32 rounding aside
        assert np.array_equal(uv[idx >= 0][:, 1] * 64 + uv[idx >= 0][:, 0], idx[idx >= 0])
        assert _project(pts.astype(np.float32), T, K)[1] is None

    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    for corner in (np.s_[0:5, 0:4], np.s_[20:26, 30:33], np.s_[44:48, 60:64]):
        mask = np.zeros((48, 64), bool)
        mask[corner] = rng.random(mask[corner].shape) > 0.3
        whole = cv2.dilate(mask.astype(np.uint8), kernel) > 0
        assert np.array_equal(_dilated(mask, kernel, 3), whole)
    assert not _dilated(np.zeros((48, 64), bool), kernel, 3).any()


def test_the_hull_render_in_a_box_is_the_whole_image_one():
    """_render z-buffers and splats only in the box around the pixels the voxels hit: the
    same depth image as a z-buffer and erosion of the whole image, at the image's edges too."""
    import cv2

    from labeler.consensus import _project, _render
    from robot_io.types import Intrinsics

    K = Intrinsics(width=64, height=48, fx=60.0, fy=61.0, cx=31.5, cy=24.2)
    rng = np.random.default_rng(5)
    for center in ((0.0, 0.0), (-0.26, -0.19), (0.26, 0.19)):  # in the middle, at two corners
        pts = np.column_stack([rng.normal(center, 0.04, (600, 2)), rng.uniform(0.4, 0.6, 600)])
        pts = pts.astype(np.float32)
        idx, _, z = _project(pts, np.eye(4), K)
        ok = idx >= 0
        assert ok.sum() > 50
        whole = np.full(64 * 48, np.float32(1e3))
        np.minimum.at(whole, idx[ok], z[ok])
        r = max(int(np.ceil(0.5 * 0.01 * K.fx / float(z[ok].min()))), 1)
        whole = cv2.erode(whole.reshape(48, 64), np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        whole[whole >= 1e3] = 0.0
        got, bounds = _render(pts, np.eye(4), K, 0.01)
        assert np.array_equal(got, whole)
        rows, cols = np.nonzero(whole)
        assert bounds == (rows.min(), rows.max(), cols.min(), cols.max())


@pytest.fixture(scope="module")
def water_bottle_round(tmp_path_factory):
    """A transparent bottle lying in the bin (seed 1): the low views see it against the
    back wall, of its own grey, and their masks come out blotched (IoU 0.55 and 0.62)."""
    from collector.runner import collect_sim_session

    out = tmp_path_factory.mktemp("bottle") / "session"
    collect_sim_session(out, objects=["water_bottle"], rounds=1, grid="five", seed=1)
    return _labeled_round(out, "water_bottle")


def test_a_transparent_objects_blotched_views_are_closed_where_the_hull_agrees(
    water_bottle_round,
):
    s, model, views, truth = water_bottle_round
    cfg = LabelerConfig().consensus
    result = round_consensus(
        views, s.intrinsics, np.linalg.inv(model.T_workcell_world), model.keep_box, cfg
    )
    assert result.round_stats["without_depth"] == "voxel hull"
    before = [_iou(v.mask, t) for v, t in zip(views, truth, strict=True)]
    after = [_iou(m, t) for m, t in zip(result.masks, truth, strict=True)]
    blotched = [i for i, b in enumerate(before) if b < 0.8]
    assert len(blotched) == 2, np.round(before, 3)
    for i in blotched:
        assert after[i] >= before[i] + 0.15, (before[i], after[i])
    for i, (v, m, t) in enumerate(zip(views, result.masks, truth, strict=True)):
        assert after[i] >= before[i] - 1e-9
        assert (m & ~v.mask & ~t).sum() <= 0.01 * t.sum()  # what it adds is the bottle


def test_a_hull_round_votes_only_near_the_object_and_labels_the_same(
    water_bottle_round, monkeypatch
):
    """hull_vote_px: in a round with a voxel hull the surface vote skips the pixels with
    depth far from the view's mask and the hull's image (the surfaces around the object):
    the masks are those of a vote over the whole crop, from a fraction of the votes."""
    import labeler.consensus as consensus

    s, model, views, _truth = water_bottle_round
    voted: list[int] = []
    real = consensus._surface_votes

    def counting(views_, tasks, *args):
        voted.append(sum(int(np.count_nonzero(w)) for _, _, w in tasks))
        return real(views_, tasks, *args)

    monkeypatch.setattr(consensus, "_surface_votes", counting)
    runs = {}
    for px in (LabelerConfig().consensus.hull_vote_px, 0):
        cfg = LabelerConfig().consensus
        cfg.hull_vote_px = px
        voted.clear()
        result = round_consensus(
            views, s.intrinsics, np.linalg.inv(model.T_workcell_world), model.keep_box, cfg
        )
        runs[px] = (result, sum(voted))
    (near, n_near), (everywhere, n_all) = runs[LabelerConfig().consensus.hull_vote_px], runs[0]
    assert near.round_stats["without_depth"] == "voxel hull"
    for a, b in zip(near.masks, everywhere.masks, strict=True):
        assert np.array_equal(a, b)
    assert np.allclose(near.agreement, everywhere.agreement, atol=0.01)
    assert n_near < 0.5 * n_all, (n_near, n_all)


def test_the_carving_drops_only_voxels_that_cannot_be_occupied(water_bottle_round):
    """_votes drops a voxel from the later views once no view could make it occupied: the
    occupancy is that of every voxel through every view, and every voxel kept has the same
    votes, bit for bit."""
    from labeler.consensus import _grid, _votes

    s, model, views, _truth = water_bottle_round
    cfg = LabelerConfig().consensus
    T_box_world = model.T_workcell_world
    lo, hi = model.keep_box
    masks = [v.mask for v in views]
    for voxel, share in ((cfg.coarse_voxel_m, 0.5), (cfg.voxel_m, cfg.free_share)):
        pts, _ = _grid(np.asarray(lo), np.asarray(hi), voxel)
        fast = _votes(pts, views, masks, s.intrinsics, T_box_world, voxel, cfg, share)
        full = _votes(pts, views, masks, s.intrinsics, T_box_world, voxel, cfg, share, False)
        dropped = fast[0] < 0
        assert 0.2 * len(pts) < dropped.sum() < len(pts), dropped.sum()  # it does drop
        kept = ~dropped
        assert np.array_equal(fast[0][kept], full[0][kept])
        assert np.array_equal(fast[1][kept], full[1][kept])
        occ = [(p >= cfg.min_support) & (f <= share * (p + f)) for p, f in (fast, full)]
        assert np.array_equal(occ[0], occ[1]) and occ[1].any()


def test_the_contact_sheet_shows_the_labels_after_the_consensus(water_bottle_round, monkeypatch):
    """A round's tiles wait for its consensus: each shows the verdict and the mask the run
    holds, not the per-view label that the consensus then rewrote."""
    from labeler.run import OverlaySheets

    shown = {}
    real = OverlaySheets.add_tile

    def spy(self, capture, small, label):
        mask = None if label.mask is None else int(np.count_nonzero(label.mask))
        shown[capture.key] = (bool(label.accepted), mask)
        real(self, capture, small, label)

    monkeypatch.setattr(OverlaySheets, "add_tile", spy)
    s = Session.open(water_bottle_round[0].path)  # its blotched views get closed
    summary = label_session(s.path, run="sheets", overlays=True)
    changed = 0
    for c in s.object_captures():
        folder = s.label_dir("sheets", c)
        rec = json.loads((folder / "label.json").read_text())
        has_mask = (folder / "mask.png").is_file()
        mask = int(np.count_nonzero(read_png(folder / "mask.png", "mask"))) if has_mask else None
        assert shown[c.key] == (rec["accepted"], mask), c.key
        st = rec["consensus"]
        changed += bool(st.get("confirmed") or st.get("added") != st.get("removed"))
    assert changed, "no view changed by its round: the check would see nothing"
    assert len(list(summary.overlays.glob("*.png"))) == len(s.round_passes())


def test_gap_closing_in_a_box_around_the_mask_is_the_whole_crops():
    """_close_gaps closes only in the box 2r around the mask: the pixels a closing of the
    whole crop (and fill_holes over it) adds, with the mask in the middle and at the edges."""
    import cv2

    from labeler.consensus import _close_gaps
    from labeler.fuse import fill_holes
    from robot_io.types import Intrinsics

    K = Intrinsics(width=200, height=120, fx=300.0, fy=300.0, cx=99.5, cy=59.5)
    rng = np.random.default_rng(7)
    crop = np.s_[5:115, 10:190]
    for rows, cols in ((np.s_[40:80], np.s_[70:130]), (np.s_[5:40], np.s_[10:60]),
                       (np.s_[90:115], np.s_[150:190])):  # fmt: skip
        mask = np.zeros((120, 200), bool)
        mask[rows, cols] = rng.random(mask[rows, cols].shape) > 0.35  # blotched
        hull = np.zeros((120, 200), np.float32)
        hull[rows, cols] = 0.5
        r = int(np.ceil(0.015 * K.fx / 0.5))
        k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        m = mask[crop].astype(np.uint8)
        want = mask.copy()
        want[crop] |= fill_holes(cv2.morphologyEx(m, cv2.MORPH_CLOSE, k) > 0) & (hull[crop] > 0)
        got = _close_gaps(mask, hull, crop, K, 0.015)
        assert np.array_equal(got, want) and (got & ~mask).sum() > 100


def test_gap_closing_keeps_a_notch_the_hull_carved_open():
    """A U-shaped mask with a blotch in one arm: the closing would bridge the notch too,
    but the hull (what no view sees through) has no voxel there, so the notch stays."""
    K = Intrinsics(200, 120, 300.0, 300.0, 100.0, 60.0)
    mask = np.zeros((120, 200), bool)
    mask[20:100, 40:160] = True
    mask[20:80, 85:115] = False  # the notch, 30 px wide
    mask[40:50, 50:58] = False  # a blotch, open to nothing but the arm
    mask[90:100, 60:64] = False  # a bite out of the bottom edge, 4 px
    hull = np.zeros((120, 200), np.float32)
    hull[18:102, 38:162] = 0.5
    hull[18:80, 83:117] = 0.0  # carved: a view saw through the notch
    out = _close_gaps(mask, hull, np.s_[0:120, 0:200], K, 0.015)  # 9 px at 0.5 m
    assert out[40:50, 50:58].all() and out[90:99, 60:64].all()  # (a closing leaves the rim row)
    assert not out[20:78, 85:115].any()
    assert not (out & ~mask & ~(hull > 0)).any()  # it adds only where the hull projects

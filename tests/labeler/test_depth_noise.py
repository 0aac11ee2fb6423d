"""The depth noise the 2D pipeline's 5x5 median keeps, measured on the view
(labeler.pipeline2d.median_noise_factor), not assumed independent from pixel to pixel; the
noise measured where objects never are, on the far side of the difference, for the view and
region by region (labeler.depth_noise); the pixels whose depth did not change, told by that
noise alone (unchanged_depth)."""

from __future__ import annotations

import cv2
import numpy as np

from labeler.config import LabelerConfig
from labeler.depth_noise import far_side_noise, local_noise_map, measured_noise, unchanged_depth
from labeler.pipeline2d import median_noise_factor

FX = 615.0  # the focal length (px) of the 640 x 480 views below, as the simulator's


def _factor(diff: np.ndarray, calm: np.ndarray | None = None) -> float:
    diff = diff.astype(np.float32)
    med = cv2.medianBlur(diff, 5)
    den = np.full(diff.shape, 25.0, np.float32)
    z = np.full(diff.shape, 0.6, np.float32)
    return median_noise_factor(
        diff, med, den, z, np.ones(diff.shape, bool) if calm is None else calm
    )


def test_independent_noise_keeps_the_factor_at_one_blobs_raise_it():
    rng = np.random.default_rng(1)
    iid = rng.normal(0, 0.001, (120, 160))
    assert _factor(iid) < 1.1
    # a stereo sensor's noise: blobs ~8 px wide over a little independent noise
    blobs = cv2.GaussianBlur(rng.normal(0, 1, (120, 160)).astype(np.float32), (0, 0), 4)
    blobs *= 0.001 / blobs.std()
    assert _factor(blobs + rng.normal(0, 0.0003, (120, 160))) > 2.5


def test_a_view_full_of_objects_measures_its_background_not_its_objects():
    rng = np.random.default_rng(2)
    diff = rng.normal(0, 0.001, (120, 160))
    yy, xx = np.mgrid[:120, :160]
    objects = (xx > 20) & (xx < 150) & (yy > 10)  # most of the view: smooth object surfaces
    diff[objects] += 0.03 + 0.0004 * xx[objects] + 0.0002 * yy[objects]
    assert _factor(diff, calm=~objects) < 1.1
    assert _factor(diff) > 2.5  # measured on everything, the objects' shape passes for noise


def test_unchanged_depth_finds_the_background_of_a_view_full_of_objects():
    """Three quarters of the view came nearer (objects 1-8 cm tall): the pixels whose depth
    did not change are found by the noise on the side objects never reach, as a symmetric
    spread (which the objects' heights would set) could not."""
    rng = np.random.default_rng(3)
    H, W = 240, 320
    bg = np.full((H, W), 0.6, np.float32)
    sigma = 0.004 * 0.6**2  # b = 0.004
    frame = bg + rng.normal(0, sigma, (H, W)).astype(np.float32)
    yy, xx = np.mgrid[:H, :W]
    objects = (xx > 40) & (yy > 20)  # 78 % of the view
    frame[objects] -= (0.01 + 0.07 * rng.random((H, W)).astype(np.float32))[objects]
    same = unchanged_depth(frame, bg)
    assert same is not None
    assert same[~objects].mean() > 0.97  # 3 spreads keep nearly all of the background ...
    assert same[objects].mean() < 0.01  # ... and none of the objects
    # a spread of the whole difference would take the objects' heights for noise
    spread = 1.4826 * np.median(np.abs((frame - bg) - np.median(frame - bg)))
    assert spread > 5 * sigma


def _plane_with_noise(rng, b: float, H: int = 240, W: int = 320):
    bg = np.full((H, W), 0.6, np.float32)
    frame = bg + rng.normal(0, b * 0.6**2, (H, W)).astype(np.float32)
    return frame, bg


def test_far_side_noise_measures_the_sensor_in_a_view_the_objects_fill():
    """Objects only bring depth nearer: the far side of the difference measures the noise
    whatever share of the view they fill (here 78 %, 1-8 cm tall). b of one frame's
    difference against a noise-free background is the difference's own spread / sqrt(2)."""
    rng = np.random.default_rng(4)
    frame, bg = _plane_with_noise(rng, 0.004)
    yy, xx = np.mgrid[: frame.shape[0], : frame.shape[1]]
    objects = (xx > 40) & (yy > 20)
    frame[objects] -= (0.01 + 0.07 * rng.random(frame.shape).astype(np.float32))[objects]
    b, center, n = far_side_noise(frame, bg)
    assert n > 1000 and abs(center) < 0.002
    assert 0.85 < b * np.sqrt(2.0) / 0.004 < 1.15, b


def test_the_noise_map_raises_b_where_the_sensor_reread_a_surface_and_nowhere_else():
    """A wall re-read a few noise spreads off, nearer in its middle and farther on its sides
    (what the SR300 did to the far wall of the ARC tote once items filled its view, 2-6
    times its b): b is raised over the whole re-read span, its nearer middle included (it
    has no far side of its own: the regions beside it raise it), and nowhere else. Noise
    alone gives no map."""
    rng = np.random.default_rng(5)
    frame, bg = _plane_with_noise(rng, 0.002, 480, 640)
    b, mode, _ = far_side_noise(frame, bg)
    assert local_noise_map(frame, bg, b, mode, FX) is None
    yy, xx = np.mgrid[:480, :640]
    wall = yy < 96
    off = np.abs(xx - 320)
    reread = np.where(off < 64, 0.004, np.where(off < 192, -0.004, 0.0)).astype(np.float32)
    frame[wall] -= reread[wall]  # 4 mm nearer over 128 px, farther over 128 px each side
    b, mode, _ = far_side_noise(frame, bg)
    noise_map = local_noise_map(frame, bg, b, mode, FX)
    assert noise_map is not None and noise_map.shape == frame.shape
    assert noise_map[:64, 128:512].min() > 2 * b, noise_map[:64, 128:512].min() / b
    assert np.allclose(noise_map[300:], np.float32(b))


def test_the_noise_map_of_a_view_cut_narrower_maps_the_same_surface_alike():
    """The same re-read wall seen by a narrower sensor (columns 80-560 of the view): its
    regions span the same angle of the view (REGION_RAD), so the re-read span is raised as
    in the whole view. While they were a tenth of the image's width (48 px here, 64 in the
    whole view) the middle of the span fell out of their reach (b there not raised)."""
    rng = np.random.default_rng(5)
    frame, bg = _plane_with_noise(rng, 0.002, 480, 640)
    yy, xx = np.mgrid[:480, :640]
    wall = yy < 96
    off = np.abs(xx - 320)
    reread = np.where(off < 96, 0.004, np.where(off < 192, -0.004, 0.0)).astype(np.float32)
    frame[wall] -= reread[wall]  # 4 mm nearer over 192 px, farther over 96 px each side
    for x0, x1 in ((0, 640), (80, 560)):
        f, g = frame[:, x0:x1], bg[:, x0:x1]
        b, mode, _ = far_side_noise(f, g)
        noise_map = local_noise_map(f, g, b, mode, FX)
        assert noise_map is not None
        span = noise_map[:64, 128 - x0 : 512 - x0]
        assert span.min() > 2 * b, ((x0, x1), span.min() / b)


def test_a_transparent_object_seen_through_leaves_the_noise_map_alone():
    """Refraction sends a transparent object's readings to another surface, tens of noise
    spreads beyond the background (the simulator's bottle: 16-250 times): that is the
    object's evidence, and no region around it is raised, however re-read its rim looks."""
    rng = np.random.default_rng(6)
    frame, bg = _plane_with_noise(rng, 0.002, 480, 640)
    yy, xx = np.mgrid[:480, :640]
    bottle = (np.abs(xx - 320) < 40) & (yy > 200) & (yy < 400)
    frame[bottle] += (0.05 + 0.15 * rng.random((480, 640)).astype(np.float32))[bottle]
    rim = (np.abs(xx - 320) >= 40) & (np.abs(xx - 320) < 48) & (yy > 200) & (yy < 400)
    frame[rim] += 0.01  # mixed pixels at its rim: a few spreads farther
    b, center, _ = far_side_noise(frame, bg)
    noise_map = local_noise_map(frame, bg, b, center, FX)
    assert noise_map is None or np.allclose(noise_map[150:450, 200:440], np.float32(b))


def test_a_background_frame_off_by_a_few_pixels_is_measured_where_it_is_registered():
    """A wall over a floor seen at a slant, whose background frame was captured 6 px off (a
    camera 2-3 mm off): against the background as it is, the floor reads 7 mm farther and
    its regions pass for noise several times the sensor's; measured also against the
    background as the image registration resamples it, every region takes the lower
    reading."""
    rng = np.random.default_rng(5)
    H, W = 480, 640
    yy = np.mgrid[:H, :W][0].astype(np.float32)
    # a wall at 1 m above a floor from 1 m at mid-height to 0.4 m at the bottom
    scene = np.where(yy < H / 2, 1.0, 1.0 - 1.2 * (yy - H / 2) / H).astype(np.float32)
    b = 0.004

    def read(z):
        return z + rng.normal(0, 1, (H, W)).astype(np.float32) * np.float32(b) * z**2

    frame = read(scene)
    bg = read(np.roll(scene, -6, axis=0))  # bg[y] shows what the frame sees at y + 6
    bg[-6:] = 0
    registered = np.roll(bg, 6, axis=0)
    registered[:6] = 0
    config = LabelerConfig()
    (_, b_as_is), map_as_is = measured_noise(frame, (bg,), FX, config)
    assert map_as_is is not None and map_as_is.max() > 3 * b
    (_, b_both), map_both = measured_noise(frame, (bg, registered), FX, config)
    assert abs(b_both - b) < 0.3 * b
    assert map_both is None or map_both.max() < 1.5 * b

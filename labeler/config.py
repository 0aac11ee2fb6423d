"""The labeler config: typed dataclasses, loaded from TOML ([label] sections), hashed.

    [label.pipeline2d]  image registration and colour/depth differencing
    [label.pipeline3d]  background model, distance field, ICP, distance threshold
    [label.fuse]        how the two masks become one
    [label.quality]     the per-frame score and the rejection threshold
    [label.consensus]   the round consensus of the views of a round (labeler.consensus)

Noise-like constants are not the simulator's: what a sensor's noise, a lighting change or the
background model's own error does to each statistic is measured per session from the background
pass (robust spreads of colour and depth, ICP residuals, background-point distances); the
constants below are floors and factors on those measurements, each commented with the physical
quantity it stands for.

`robolabel config show` prints every default. The config hash (sha256 of the canonical JSON
of the whole config) goes into run.json and every label.json, so a relabel can tell
whether a label was made with the same settings.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datasets.config_file import read_toml
from labeler.errors import LabelError

LABELER_VERSION = "0.3.0"  # the method: bumped when labels of the same inputs and config change


@functools.lru_cache(maxsize=1)
def method_digest() -> str:
    """sha256 (first 12 hex digits) of the labeler package's source: the method as code. A
    run and its labels record it beside LABELER_VERSION, so that labels of a changed method
    never pass for current ones when the version was not bumped (a relabel after an upgrade
    would otherwise resume the old run and keep the old labels)."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0")
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


@dataclass
class Pipeline2DConfig:
    """Register the object frame to its background frame, then difference them."""

    # ECC registration, coarse to fine: image widths of the pyramid levels (the last one is
    # the finest level ECC runs on; the warp is scaled up to full resolution).
    ecc_levels: list[int] = field(default_factory=lambda: [160, 320])
    ecc_motion: str = "affine"  # translation, euclidean, affine
    ecc_iterations: int = 40
    ecc_fine_iterations: int = 3  # iterations on the finer levels ...
    ecc_polish_px: float = 0.5  # ... run only when the coarse warp moves pixels this much
    ecc_eps: float = 1e-5
    ecc_gauss: int = 3
    ecc_max_shift_px: float = 30.0  # a larger full-resolution shift is a failed registration
    ecc_min_cc: float = 0.6  # ECC correlation below this: registration failed
    # colour differencing: per-pixel distances divided by their robust (MAD) spread over the
    # frame; a pixel is foreground above `color_k` spreads (and above the absolute floors)
    color_k: float = 6.0
    # residual misregistration (px) tolerated: each frame pixel is compared with the range of
    # background values in this radius (one more after a background-motion compensation)
    tolerance_px: int = 1
    # floors under the measured spreads: a white-balance drift of an unchanged scene moves rg
    # chromaticity by a few hundredths, auto exposure and flicker brightness by a few percent
    chroma_min: float = 0.035  # rg-chromaticity distance floor
    value_min: float = 0.10  # relative brightness change floor (after gain compensation)
    alpha_min: float = 0.5  # colour change below this share of the local max is blur spill
    # depth differencing: |d - d_bg| above max(depth_k * sigma(z), depth_min_m)
    depth_k: float = 4.0
    depth_min_m: float = 0.004  # a few depth quantisation steps of a 0.1-1 mm/unit sensor
    # sigma(z) floor = a + b z^2 (m): an active-stereo or structured-light sensor at its best
    # (about 1.3 mm at 0.5 m); the noise measured between the background frames raises it
    depth_noise_a: float = 0.0008
    depth_noise_b: float = 0.002
    depth_slope_px: float = 1.0  # residual misregistration tolerated on steep surfaces (px)
    # depth that vanished where the background had it (objects with no return): weight of
    # that cue relative to a colour change at threshold
    vanished_weight: float = 0.8
    open_px: int = 1
    close_px: int = 2
    min_component_frac: float = 0.00015  # components smaller than this fraction of the image go


@dataclass
class Pipeline3DConfig:
    """Points to the workcell frame, align to the background model, distance, project."""

    model_voxel_m: float = 0.003  # voxel filter of the fused background model
    field_voxel_m: float = 0.002  # distance field resolution
    field_margin_m: float = 0.04  # field box = model interior box grown by this
    field_clamp_m: float = 0.03  # distances beyond this are stored as this
    # a point farther than this from the model is foreground: the smallest object height the 3D
    # cue claims alone (thinner objects need the 2D cue and the lift test in [label.fuse])
    fg_distance_m: float = 0.006
    noise_k: float = 3.0  # ... and farther than noise_k * sigma(z) of the depth noise
    # the workcell interior box (workcell frame) grown by this is where objects may be
    interior_margin_m: float = 0.01
    # without a workcell pose the interior is the box around the background surface the
    # cameras look at, grown by this: how far objects may stand in front of that surface
    # (above a tote's rim, out of a bin's opening)
    surface_box_margin_m: float = 0.05
    # ICP: run only when the frame disagrees with the model at the arm's pose
    icp: str = "auto"  # auto, always, never
    # ICP runs when the frame's points sit farther from the model (mean distance of the points
    # within 15 mm) than icp_trigger_factor x what the background frames themselves did (the
    # background pass measures the noise and voxel quantisation of that statistic) ...
    icp_trigger_factor: float = 1.5
    # ... or than this, for a model that no background frame measured (a pre-scanned file)
    icp_trigger_m: float = 0.0021
    # ... or the image registration to the background frame shifting more than this (px)
    icp_trigger_shift_px: float = 3.0
    # when the image registration cannot tell, a failed ICP fails the frame only when the
    # residual was this many times the trigger (evidently moved); else the arm's pose is kept
    icp_reject_factor: float = 3.0
    # an aligned frame counts as on the model when its residual is at most the trigger, or
    # at most this many times it and less than half the residual before: the trigger bounds
    # a still background's residual, and the aligned points land between the field's voxel
    # steps (quantised distances) in other places than the background frames' did
    icp_settled_factor: float = 1.25
    icp_voxel_m: float = 0.01
    icp_max_corr_m: list[float] = field(default_factory=lambda: [0.04, 0.02, 0.008])
    icp_iterations: int = 30
    # an ICP stage stops when an iteration changes its fitness and inlier RMSE by less than
    # this fraction: 1e-5 of a 2 mm RMSE is 0.02 um; the 1e-6 before it took 47 % longer (39
    # against 26 ms a moved frame) for up to 0.3 mm of creep along weakly held directions
    icp_relative_change: float = 1e-5
    icp_min_fitness: float = 0.5  # fraction of frame points with a model point near them
    icp_max_rmse_m: float = 0.006
    icp_max_motion_m: float = 0.05
    # eigenvalue of the scaled normal matrix (trace 2, a fair share 1/3) below which the
    # surfaces in view do not pin a direction of the motion down (a floor seen alone: sliding
    # across it); ICP's correction along such a direction is dropped and the arm's pose kept
    icp_degenerate_eig: float = 0.04
    densify_px: int = 5  # holes in the depth: the 3D mask is a vote in this window ...
    densify_min_valid: float = 10.0  # ... grown until it holds this many valid pixels
    densify_vote: float = 0.5  # fraction of the window's valid pixels that must be foreground
    open_px: int = 1
    close_px: int = 2
    min_component_frac: float = 0.00015


@dataclass
class FuseConfig:
    """Where depth is valid the 3D decision leads; where it is missing, 2D decides."""

    # after ICP moved the background by more than this, the background frame is re-projected
    # along the motion before 2D differencing (image registration cannot model parallax)
    moved_m: float = 0.001
    # thin objects: where 3D sees a small positive offset from the model and 2D sees a
    # change, the pixel is foreground
    # a brightness-only change where depth is valid counts with this weight (1 = like the
    # colour cues; transparent objects in front of a dark background show only this)
    value_weight_valid: float = 0.7
    steady_gain: float = 0.05  # ... if every channel's gain is within this of 1
    # a component is kept when 3D supports this share of it, or it is mostly without depth,
    # or its points sit lift above the model (max(lift_min_m, lift_factor x the mean
    # distance of background points)), or (background not moved) its mean chroma score is
    # at least strong_chroma
    support3d_frac: float = 0.05
    # without a background model (2D alone): the share of a component that a colour change
    # or a depth step must support (the rest may be brightness: the object's own shading)
    support2d_frac: float = 0.3
    lift_min_m: float = 0.0018
    lift_factor: float = 2.2
    strong_chroma: float = 1.5
    # after a large background move (uncovered surfaces, parallax at edges) the strong colour
    # change must be this much stronger
    strong_chroma_moved: float = 1.5
    large_move_m: float = 0.01
    min_component_frac: float = 0.0002
    fill_holes: bool = True
    # the coarse pass sees the frame subsampled to about this width (every 4th pixel of a
    # 640 px frame, every 8th of a 1280 px one): the frame-wide statistics it measures (gain,
    # colour thresholds, how much depth noise the 5x5 median keeps) then sample the scene
    # alike at any sensor resolution
    coarse_width_px: int = 160
    crop_margin_px: int = 16  # full-resolution margin around the coarse mask's bounding box
    open_px: int = 0  # opening of the per-pixel decision (an opening erases 2 px slivers)
    median_px: int = 1  # median filter radius of the per-pixel decision (0 on the coarse pass)

    def coarse_step(self, width: int) -> int:
        """The coarse pass's subsampling step for a frame `width` pixels wide."""
        return max(1, int(width / max(self.coarse_width_px, 1) + 0.5))


@dataclass
class QualityConfig:
    """Per-frame score in [0, 1]; frames below `min_quality` are rejected, not trained on."""

    # a frame is trained on when every way of failing scores high: each factor is a ramp that
    # reaches 1 on clean evidence, so a product under 0.8 means one of them visibly failed
    min_quality: float = 0.8
    min_pixels: int = 60  # a mask smaller than this is 'no object found'
    max_fraction: float = 0.5  # a mask larger than this fraction of the image is implausible
    agreement_floor: float = 0.5  # 2D/3D agreement IoU that maps to a score of 0
    stability_floor: float = 0.5  # threshold-stability IoU that maps to a score of 0 ...
    stability_full: float = 0.8  # ... and to 1
    # the image registration's fit (the background frame's correlation with the frame where
    # nothing changed, over what the sensor's noise allows: 1 = as good as the noise lets
    # it be) that maps to a score of 0 (half the texture explained) ...
    registration_floor: float = 0.5
    registration_full: float = 0.8  # ... and to 1


@dataclass
class ConsensusConfig:
    """Round consensus (labeler.consensus): the views of a round with camera poses fused in
    a voxel grid of the interior and projected back to correct each view's mask."""

    enabled: bool = True  # off: the per-view labels alone (`--no-consensus`)
    min_views: int = 3  # a round with fewer posed views skips the consensus
    # ... and one whose views' weights (1 accepted, rejected_weight rejected) sum to less than
    # this share of its views is left as is: most of its views failed
    min_accepted_share: float = 0.5
    # mask pixels without depth: when at least rays_min_depth_share of the round's mask
    # pixels have depth, each such pixel's ray is tested against the other views (exact);
    # else (an object without depth return) the voxel hull of the round
    rays: bool = True
    rays_min_depth_share: float = 0.8
    hull: bool = True
    ray_step_m: float = 0.005  # the points along a ray
    ray_samples: int = 96
    voxel_m: float = 0.006  # the carving grid (only around the object; pixels without depth)
    region_margin_m: float = 0.02  # the grid: the box of the views' object points grown by this
    # ... or, without any, a coarse hull of the masks (its box and cells: where the fine
    # voxels are carved; they lie on one lattice over the interior, so a coarser hull
    # carves the same fine one, only more of it)
    coarse_voxel_m: float = 0.02
    min_support: float = 1.5  # object votes (view weights) a voxel needs ...
    free_share: float = 0.3  # ... and free votes at most this share of its votes
    depth_tol_m: float = 0.002  # a voxel this close to a measured surface is on it
    # a view whose mask says object on a depth that did not move (seen through a
    # transparent object, or a thin one flush with the surface) votes object with this weight
    see_through_weight: float = 0.5
    depth_noise_a: float = 0.0008  # sigma(z) = a + b z^2 widens that tolerance
    depth_noise_b: float = 0.002
    noise_k: float = 2.5
    vote_step: int = 4  # surface votes on every n-th pixel first, then near what changed
    neighbours: int = 6  # the views nearest a view's camera vote on its surface points
    # ... in a round with a voxel hull, only on the pixels with depth within this many
    # pixels of the view's mask or the hull's image (the object is there; the rest of the
    # crop is the surfaces around it: a tenth of the votes in the hull round of `bench speed`)
    hull_vote_px: int = 8
    crop_margin_px: int = 24  # around the object's image in a view
    decisive: float = 0.7  # share of the votes that overrules a view's own mask
    min_change_px: int = 20
    accepted_open_px: int = 2  # an accepted view: only disagreements wider than this ...
    accepted_min_change_px: int = (
        150  # ... and at least this large  # smaller disagreements keep the view's own mask
    )
    # a view its quality rejected that holds less than this share of the object as the
    # consensus projects it (an empty or nearly empty mask: no edge band to protect) takes
    # what the consensus adds whole, without the opening (a sliver seen edge-on is 1-3 px)
    bare_share: float = 0.25
    # a view's projection more than this share made by the hull (pixels without depth: the
    # coarse part) leaves the view as it is
    max_hull_share: float = 0.2
    # ... but in such a round a gap in a view's mask up to this wide (m, at the object's
    # depth: a transparent object's blotches against a surface of its own tint) is closed
    # where the hull projects too
    gap_close_m: float = 0.015
    # the view's quality is multiplied by a ramp of its agreement with the consensus (IoU of
    # its per-view mask with the consensus object as it sees it): 0 at the floor, 1 at full
    agreement_floor: float = 0.5
    agreement_full: float = 0.85
    # the projection's own edge error (px): the agreement counts relative to the IoU an
    # edge this far off leaves a compact mask of the view's size (n px: 4 sqrt(n) on its
    # edge), so that a small object is not judged by a pixel of outline
    edge_px: float = 0.5
    # ... and a view its own score rejected for weak evidence (quality at least
    # confirm_min_quality) that agrees with the consensus at confirm_agreement or more is
    # confirmed by the round: accepted, its quality raised to that agreement (a mask from
    # (4 edge_px / (1 - confirm_agreement))^2 = 400 px on: round_consensus.confirmable)
    confirm_agreement: float = 0.9
    confirm_min_quality: float = 0.3
    rejected_weight: float = 0.3  # vote weight of a view its quality rejected (accepted: 1)


@dataclass
class LabelerConfig:
    pipeline2d: Pipeline2DConfig = field(default_factory=Pipeline2DConfig)
    pipeline3d: Pipeline3DConfig = field(default_factory=Pipeline3DConfig)
    fuse: FuseConfig = field(default_factory=FuseConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    consensus: ConsensusConfig = field(default_factory=ConsensusConfig)
    # pre-scanned background model (a .ply point cloud in workcell coordinates) instead of
    # the one fused from the background pass; None = fuse from the session
    model_file: str | None = None
    # interior box of the workcell, [[xmin, ymin, zmin], [xmax, ymax, zmax]] in workcell
    # coordinates; None = from session.json's workcell size. A pre-scanned model that lacks
    # faces (APC bin models have no floor or back wall) says which here:
    interior: list[list[float]] | None = None
    open_faces_margin_m: dict[str, float] = field(default_factory=dict)  # e.g. {"zmin": 0.01}
    # without a background frame only the 3D pipeline can run: reject such frames (True), or
    # accept 3D-only labels (sessions with a pre-scanned model and no background pass)
    require_background_frame: bool = True

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def hash(self) -> str:
        return config_hash(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LabelerConfig:
        d = dict(d)
        sections = {
            "pipeline2d": Pipeline2DConfig,
            "pipeline3d": Pipeline3DConfig,
            "fuse": FuseConfig,
            "quality": QualityConfig,
            "consensus": ConsensusConfig,
        }
        kwargs: dict[str, Any] = {}
        for name, typ in sections.items():
            kwargs[name] = _section(typ, d.pop(name, {}), f"label.{name}")
        known = {f.name for f in dataclasses.fields(cls)} - set(sections)
        unknown = sorted(set(d) - known)
        if unknown:
            raise LabelError(
                f"unknown [label] key(s) {unknown}; known: {sorted(known | set(sections))}"
            )
        kwargs.update(d)
        return cls(**kwargs)


def _section(typ: type, values: dict[str, Any], name: str) -> Any:
    if not isinstance(values, dict):
        raise LabelError(f"[{name}] must be a table of settings, got {values!r}")
    known = {f.name for f in dataclasses.fields(typ)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise LabelError(f"unknown [{name}] key(s) {unknown}; known: {sorted(known)}")
    return typ(**values)


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


_HASHES: dict[str, str] = {}  # config_hash by the config's repr


def config_hash(config: LabelerConfig) -> str:
    """sha256 hex of the canonical JSON of the full config. Kept by the config's repr, which
    names every value as the JSON does and takes a sixth of the time to make (the relabel
    asks for the hash two or three times a frame)."""
    key = repr(config)
    digest = _HASHES.get(key)
    if digest is None:
        digest = hashlib.sha256(canonical_json(config.to_dict()).encode()).hexdigest()
        if len(_HASHES) >= 64:
            _HASHES.clear()
        _HASHES[key] = digest
    return digest


def load_config(path: Path | None) -> LabelerConfig:
    """The defaults, updated by the [label] table of a TOML file (when given)."""
    if path is None:
        return LabelerConfig()
    path = Path(path)
    data = read_toml(path, LabelError)
    section = data.get("label")
    if section is None:
        raise LabelError(f"{path}: expected a [label] table (see `robolabel config show`)")
    cfg = LabelerConfig.from_dict(section)
    if cfg.model_file and not Path(cfg.model_file).is_absolute():
        # a pre-scanned model named relative to the config file that names it
        cfg.model_file = str((path.parent / cfg.model_file).resolve())
    return cfg

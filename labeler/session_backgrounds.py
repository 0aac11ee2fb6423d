"""What each view of a session is compared with: its background frame and its background
model, as far as the session's data allows.

    bgs = SessionBackgrounds(session, config)
    frame = bgs.frame(view)      # RGBDFrame or None (decoded once, kept for the next rounds)
    model = bgs.model(view)      # BackgroundModel or None (built once, cached on disk)

- Camera poses known (collected sessions, APC scenes, imports with poses): one model fused
  from every background frame, in the workcell frame, or in the world frame when the
  workcell's pose is unknown (the interior then comes from the background's surface).
- No camera poses (imported PNG pairs): every view is its own world; its model is fused
  from its own background frame, in its camera frame.
- A pre-scanned model (config.model_file): that model at the session's workcell pose, for
  every view; a view without a background frame gets one rendered from the model.
A view with neither a background frame nor a model gets None for both; label_frame then
rejects its frames with that reason. Nothing here falls back to a default workcell pose.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np

from datasets.session import BACKGROUND, Session
from labeler.background import BackgroundModel, load_background_model, session_cache_key
from labeler.config import LabelerConfig
from labeler.prescanned import render_background
from robot_io.types import RGBDFrame


class SessionBackgrounds:
    """Background frames and models of one session's views; see the module docstring.
    keep_frames: how many decoded background frames to keep (None: all). model: the
    session-wide model when the caller has it already (not for per-view sessions)."""

    def __init__(
        self,
        session: Session,
        config: LabelerConfig,
        use_cache: bool = True,
        keep_frames: int | None = None,
        model: BackgroundModel | None = None,
    ) -> None:
        self.session = session
        self.config = config
        self.use_cache = use_cache
        self.keep_frames = keep_frames
        self.per_view = not config.model_file and not session.camera_poses_known
        self._frames: OrderedDict[int, RGBDFrame | None] = OrderedDict()
        self._models: dict[int | None, BackgroundModel | None] = {}
        if model is not None:
            self._models[None] = model

    # ---- frames --------------------------------------------------------------------------

    def has_frame(self, view: int) -> bool:
        return self.session.has(BACKGROUND, view)

    def frame(self, view: int, T_world_camera: np.ndarray | None = None) -> RGBDFrame | None:
        """The decoded background frame of a view; without one, the view of the pre-scanned
        model rendered at T_world_camera (labeler.prescanned.render_background; None without
        a pose or a model). An unreadable file raises SessionError (the caller reports it as
        bad input)."""
        if view in self._frames:
            self._frames.move_to_end(view)
            return self._frames[view]
        frame = None
        if self.has_frame(view):
            frame = self.session.read_frame(self.session.background(view))
        elif T_world_camera is not None and self.config.model_file:
            frame = self._render(view, T_world_camera)
        self._frames[view] = frame
        if self.keep_frames is not None:
            while len(self._frames) > self.keep_frames:
                self._frames.popitem(last=False)
        return frame

    def depth(self, view: int, T_world_camera: np.ndarray | None = None) -> np.ndarray | None:
        """The background depth of a view (meters, float32), as frame() gives it; a
        recorded frame not kept decoded has its depth read alone (the round consensus
        needs no colour, whose decode takes ~2x the depth's)."""
        if view not in self._frames and self.has_frame(view):
            return self.session.read_depth(self.session.background(view))
        frame = self.frame(view, T_world_camera)
        return None if frame is None else frame.depth

    def _render(self, view: int, T_world_camera: np.ndarray) -> RGBDFrame | None:
        model = self.model(view)
        if model is None:
            return None
        K = self.session.intrinsics
        T_workcell_camera = model.T_workcell_world @ T_world_camera
        return render_background(
            model.points, model.colors, T_workcell_camera, K, model.known, T_world_camera
        )

    # ---- models --------------------------------------------------------------------------

    def model(self, view: int) -> BackgroundModel | None:
        """The background model a view is labeled against (built on first use)."""
        key = view if self.per_view else None
        if key not in self._models:
            if (
                self.per_view
                and not self.has_frame(view)
                or not self.per_view
                and not self.config.model_file
                and not self.session.captures(BACKGROUND)
            ):
                self._models[key] = None
            else:
                self._models[key] = load_background_model(
                    self.session, self.config, self.use_cache, view=key
                )
        return self._models[key]

    def digest(self, view: int) -> str:
        """What identifies the model a view is labeled against, for a label's provenance:
        the model's sha256 (session-wide model), or the cache key of the view's own model
        (known without building it)."""
        if self.per_view:
            if not self.has_frame(view):
                return ""
            return "view-key:" + session_cache_key(self.session, self.config, view)
        model = self.model(view)
        return "" if model is None else model.sha256

    def describe(self) -> dict[str, Any]:
        """run.json's "background_model" record."""
        if self.per_view:
            return {
                "kind": "per-view",
                "frame": "camera",
                "why": "the session has no camera poses: every view is labeled against a "
                "model of its own background frame, in its camera frame",
                "views": len(self.session.captures(BACKGROUND)),
            }
        views = self.session.view_ids
        model = self.model(views[0]) if views else None
        if model is None:
            return {"kind": "none", "why": "no background frames and no model file"}
        return model.describe()

"""Every object frame of a (simulated) session labeled as label_frame labels it alone."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from datasets.session import Capture, Session
from labeler.background import load_background_model
from labeler.config import LabelerConfig
from labeler.label import Label, label_frame


def labeled_frames(
    path: Path, single_masks: bool = False
) -> Iterator[tuple[Capture, Label, np.ndarray]]:
    """(capture, label, ground-truth mask) of each object frame, labeled with the default
    config against its view's background frame and the session's background model."""
    session = Session.open(path)
    config = LabelerConfig()
    model = load_background_model(session, config)
    for c in session.object_captures():
        frame = session.read_frame(c)
        background = session.read_frame(session.background(c.view))
        label = label_frame(frame, background, model, config, single_masks=single_masks)
        yield c, label, session.read_gt_mask(c) > 0

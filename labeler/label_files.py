"""A frame's label as the files it is written to: mask.png and confidence.png, then
label.json, the completion mark. Built in memory (labeler.run.build_label), possibly
corrected there by the round consensus (labeler.round_consensus), written once.

    lf = build_label(...)        # LabelFiles: folder, PNG bytes by name, label.json as a dict
    lf.write()                   # each file atomically, label.json last
    lf.write(group)              # staged in a DurableGroup: visible when the caller commits
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datasets.atomic import DurableGroup, atomic_write_bytes, json_bytes

LABEL_JSON = "label.json"


@dataclass
class LabelFiles:
    """folder: labels/<run>/<pass>/view-XX; files: the PNGs to write, by name (a label read
    back for a rewrite holds only those it changes); doc: label.json. mask and depth: the
    mask image the files hold (nonzero: object) and the frame's depth image, decoded,
    where the caller has them."""

    folder: Path
    doc: dict[str, Any]
    files: dict[str, bytes] = field(default_factory=dict)
    mask: np.ndarray | None = None
    depth: np.ndarray | None = None

    def write(self, group: DurableGroup | None = None) -> None:
        """Each file atomically, label.json last; with `group`, staged in it (label.json as a
        mark) and an older label.json of the frame removed first, so that it can never
        vouch for the new PNGs."""
        doc = json_bytes(self.doc)
        if group is None:
            for name, data in self.files.items():
                atomic_write_bytes(self.folder / name, data)
            atomic_write_bytes(self.folder / LABEL_JSON, doc)
            return
        group.remove(self.folder / LABEL_JSON)
        for name, data in self.files.items():
            group.stage(self.folder / name, data)
        group.stage(self.folder / LABEL_JSON, doc, mark=True)

"""The calibration sanity check `robolabel label` prints before it labels: the background
spread (calibration.spread) of the session, and which calibration to redo when it is off."""

from __future__ import annotations

from pathlib import Path

from calibration.errors import CalibrationError
from datasets.errors import SessionError
from datasets.session import BACKGROUND, Session
from datasets.workcell_pose import session_spread


def calibration_check(session_path: Path) -> tuple[str, list[str]]:
    """(one line with the figures, warnings naming the calibration to redo); never raises:
    a check that cannot run says why in the first line."""
    try:
        session = Session.open(Path(session_path))
        captures = session.captures(BACKGROUND)
        if len(captures) < 2 or any(c.T_world_tool is None for c in captures):
            return (
                "calibration check skipped: it needs two or more background views with arm poses",
                [],
            )
        spread = session_spread(session)
    except (SessionError, CalibrationError) as e:
        return f"calibration check skipped: {e}", []
    used = session.meta.get("calibration", {})
    hand_eye = (used.get("hand_eye") or {}).get("file") or "the simulator's mount"
    camera = (used.get("intrinsics") or {}).get("file") or "the camera's own intrinsics"
    warnings = []
    for w in spread.warnings():
        if w.startswith("hand-eye"):
            w += (
                f": redo the hand-eye calibration (`robolabel calibrate hand-eye`; this session "
                f"used {hand_eye}) and collect again"
            )
        else:
            w += f" (this session used {camera})"
        warnings.append(w)
    return spread.describe(), warnings

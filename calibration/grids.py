"""The viewpoint grids of Zeng et al. (ICRA 2017) for a shelf bin (3x5) and a tote (3x6).

Workcell frame (robot_io.types.WorkcellSpec): origin at the center of the interior floor,
x across (right seen from the robot), y away from the robot, z up. A shelf bin opens toward
the robot (y = -depth/2), a tote opens upward (z = height).

Shelf bin: 15 cameras on a plane `standoff` in front of the opening, 3 rows (row 0 on top)
x 5 columns (col 0 on the left, seen from the robot); tote: 18 cameras on a plane
`standoff` above the rim, 3 rows (row 0 farthest from the robot) x 6 columns. Every camera
looks at its own point inside the workcell: the interior center (tote: the floor center)
moved by `AIM_SHRINK` times the camera's offset from the grid center, so the views fan out
over the interior instead of all staring at one point. Ids are zero-based, row-major.
Camera poses are OpenCV (z forward, y down): the image top is world up for a shelf bin and
the far side for a tote; image x is workcell +x in both.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibration.errors import CalibrationError
from robot_io.devices import Arm
from robot_io.errors import RobotIOError
from robot_io.poses import invert, look_at
from robot_io.types import WorkcellSpec

AIM_SHRINK = 0.5

# (rows, cols, default standoff m, half-spread of the camera positions across the grid in m)
SHELF_ROWS, SHELF_COLS = 3, 5
SHELF_STANDOFF_M = 0.38  # camera plane in front of the opening
SHELF_HALF_SPREAD = (0.12, 0.06)  # x (columns), z (rows)
TOTE_ROWS, TOTE_COLS = 3, 6
TOTE_STANDOFF_M = 0.35  # camera plane above the rim
TOTE_HALF_SPREAD = (0.20, 0.09)  # x (columns), y (rows)

SUBSETS: dict[str, dict[str, tuple[int, ...]]] = {
    "shelf_bin": {
        "full": tuple(range(SHELF_ROWS * SHELF_COLS)),
        "five": (0, 4, 7, 10, 14),
        "center": (7,),
    },
    "tote": {
        "full": tuple(range(TOTE_ROWS * TOTE_COLS)),
        "ten": (0, 2, 4, 6, 8, 9, 11, 13, 15, 17),
        "two": (7, 13),
    },
}


@dataclass
class Viewpoint:
    """One camera station: id (row-major), its grid cell, and the target (4, 4) T_world_camera."""

    id: int
    row: int
    col: int
    T_world_camera: np.ndarray = field(repr=False)

    def T_world_tool(self, T_tool_camera: np.ndarray) -> np.ndarray:
        """(4, 4) flange pose that puts the camera here: T_world_camera @ inv(T_tool_camera)."""
        return self.T_world_camera @ invert(np.asarray(T_tool_camera, dtype=np.float64))

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "row": self.row,
            "col": self.col,
            "T_world_camera": np.asarray(self.T_world_camera).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Viewpoint:
        T = np.array(d["T_world_camera"], dtype=np.float64)
        if T.shape != (4, 4):
            raise CalibrationError(
                f"expected viewpoint {d.get('id')} T_world_camera (4, 4), got {T.shape}"
            )
        return cls(int(d["id"]), int(d["row"]), int(d["col"]), T)


@dataclass
class ViewpointGrid:
    """A named selection of viewpoints of a rows x cols grid (ids keep their full-grid value)."""

    name: str
    workcell_kind: str
    rows: int
    cols: int
    viewpoints: list[Viewpoint]

    def __len__(self) -> int:
        return len(self.viewpoints)

    def __iter__(self) -> Iterator[Viewpoint]:
        return iter(self.viewpoints)

    @property
    def ids(self) -> list[int]:
        return [vp.id for vp in self.viewpoints]

    def by_id(self, id: int) -> Viewpoint:
        for vp in self.viewpoints:
            if vp.id == id:
                return vp
        raise CalibrationError(f"grid {self.name!r} has no viewpoint {id}; it has {self.ids}")

    def serpentine(self) -> list[Viewpoint]:
        """The viewpoints in boustrophedon order (row 0 left to right, row 1 back...): short
        arm motions between consecutive stations."""
        return sorted(
            self.viewpoints, key=lambda vp: (vp.row, vp.col if vp.row % 2 == 0 else -vp.col)
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "workcell_kind": self.workcell_kind,
            "rows": self.rows,
            "cols": self.cols,
            "viewpoints": [vp.to_dict() for vp in self.viewpoints],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ViewpointGrid:
        try:
            return cls(
                str(d["name"]),
                str(d["workcell_kind"]),
                int(d["rows"]),
                int(d["cols"]),
                [Viewpoint.from_dict(v) for v in d["viewpoints"]],
            )
        except KeyError as e:
            raise CalibrationError(f"viewpoint grid record is missing {e}") from None


def _full_grid_workcell(workcell: WorkcellSpec, standoff_m: float | None) -> list[Viewpoint]:
    """All viewpoints of the full grid with T_workcell_camera (not yet placed in the world)."""
    w, d, h = workcell.size
    vps: list[Viewpoint] = []
    if workcell.kind == "shelf_bin":
        s = SHELF_STANDOFF_M if standoff_m is None else standoff_m
        xs = np.linspace(-SHELF_HALF_SPREAD[0], SHELF_HALF_SPREAD[0], SHELF_COLS)
        zs = np.linspace(SHELF_HALF_SPREAD[1], -SHELF_HALF_SPREAD[1], SHELF_ROWS)  # row 0 on top
        center = np.array([0.0, 0.0, h / 2])  # interior center
        up = np.array([0.0, 0.0, 1.0])
        for r, dz in enumerate(zs):
            for c, dx in enumerate(xs):
                eye = np.array([dx, -d / 2 - s, h / 2 + dz])
                aim = center + AIM_SHRINK * np.array([dx, 0.0, dz])
                vps.append(Viewpoint(r * SHELF_COLS + c, r, c, look_at(eye, aim, up)))
    else:
        s = TOTE_STANDOFF_M if standoff_m is None else standoff_m
        xs = np.linspace(-TOTE_HALF_SPREAD[0], TOTE_HALF_SPREAD[0], TOTE_COLS)
        ys = np.linspace(TOTE_HALF_SPREAD[1], -TOTE_HALF_SPREAD[1], TOTE_ROWS)  # row 0 far
        center = np.array([0.0, 0.0, 0.0])  # floor center
        up = np.array([0.0, 1.0, 0.0])  # far side at the image top
        for r, dy in enumerate(ys):
            for c, dx in enumerate(xs):
                eye = np.array([dx, dy, h + s])
                aim = center + AIM_SHRINK * np.array([dx, dy, 0.0])
                vps.append(Viewpoint(r * TOTE_COLS + c, r, c, look_at(eye, aim, up)))
    return vps


def _parse_subset(kind: str, subset: str, n: int) -> tuple[str, tuple[int, ...]]:
    named = SUBSETS[kind]
    key = subset.strip()
    if key in named:
        return key, named[key]
    parts = [p.strip() for p in key.split(",") if p.strip()]
    if parts and all(p.lstrip("-").isdigit() for p in parts):
        ids = tuple(int(p) for p in parts)
        bad = [i for i in ids if not 0 <= i < n]
        if bad:
            raise CalibrationError(
                f"expected viewpoint ids in 0..{n - 1} for a {kind} grid, got {bad} in {subset!r}"
            )
        if len(set(ids)) != len(ids):
            raise CalibrationError(f"expected distinct viewpoint ids, got {subset!r}")
        return ",".join(str(i) for i in ids), ids
    raise CalibrationError(
        f"unknown {kind} grid subset {subset!r}; known: {', '.join(named)} "
        f"or a comma list of ids in 0..{n - 1} such as '0,3,7'"
    )


def make_grid(
    workcell: WorkcellSpec, subset: str = "full", *, standoff_m: float | None = None
) -> ViewpointGrid:
    """The paper's viewpoint grid for a workcell, placed in the world by T_world_workcell.

    subset: a named subset ("full", "five", "center" for a shelf bin; "full", "ten", "two" for
    a tote) or a comma list of ids "0,3,7". standoff_m: distance of the camera plane from the
    opening (default 0.38 m for a shelf bin, 0.35 m for a tote).
    """
    if workcell.kind not in SUBSETS:
        raise CalibrationError(
            f"expected a workcell kind in {sorted(SUBSETS)}, got {workcell.kind!r}"
        )
    if standoff_m is not None and standoff_m <= 0:
        raise CalibrationError(f"expected standoff_m > 0, got {standoff_m}")
    rows, cols = (
        (SHELF_ROWS, SHELF_COLS) if workcell.kind == "shelf_bin" else (TOTE_ROWS, TOTE_COLS)
    )
    name, ids = _parse_subset(workcell.kind, subset, rows * cols)
    full = _full_grid_workcell(workcell, standoff_m)
    T_wc = np.asarray(workcell.T_world_workcell, dtype=np.float64)
    vps = [
        Viewpoint(full[i].id, full[i].row, full[i].col, T_wc @ full[i].T_world_camera) for i in ids
    ]
    return ViewpointGrid(name, workcell.kind, rows, cols, vps)


def check_grid(grid: ViewpointGrid, arm: Arm, T_tool_camera: np.ndarray) -> None:
    """Check every viewpoint with arm.check_reachable (box + IK) before anything moves.

    Raises CalibrationError naming each failing viewpoint id and the reason.
    """
    T_tool_camera = np.asarray(T_tool_camera, dtype=np.float64)
    failures: list[str] = []
    for vp in grid:
        try:
            arm.check_reachable(vp.T_world_tool(T_tool_camera), "target")
        except RobotIOError as e:
            failures.append(f"viewpoint {vp.id} (row {vp.row}, col {vp.col}): {e}")
    if failures:
        raise CalibrationError(
            f"{len(failures)} of {len(grid)} viewpoints of grid {grid.name!r} "
            f"({grid.workcell_kind}) cannot be reached; move the workcell or the workspace box: "
            + "; ".join(failures)
        )

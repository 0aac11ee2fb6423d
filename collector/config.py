"""The collection config: which devices, which workcell and grid, which objects and rounds,
and how the session copes with a real day: capture checks, drift checks, device faults.

Loaded from a TOML file's `[collect]` (with `[collect.checks]`, `[collect.drift]`,
`[collect.faults]`), `[robot.<type>]` and `[camera.<type>]` sections (`robolabel config
show` prints them all with their defaults), then overridden by flags.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from collector.checks import CheckConfig
from collector.drift import DriftConfig
from collector.faults import FaultConfig
from datasets.config_file import read_toml
from datasets.errors import SessionError

_NESTED = {"checks": CheckConfig, "drift": DriftConfig, "faults": FaultConfig}


@dataclass
class CollectConfig:
    """One collection session. Rounds are per object: objects x rounds object rounds.

    hand_eye / intrinsics / workcell_pose: calibration files (robolabel calibrate ...);
    empty = the simulator's mount (robot sim only), the camera's own intrinsics, the
    workcell kind's default pose. inject: simulator fault injection, e.g.
    "drop=0.05,disconnect@40,enospc@60" (see `robolabel collect --help`; empty = none).
    clutter: add the objects one at a time without clearing the workcell (one round per
    object; each round's background is the previous round). operator_mistakes: with
    clutter and auto_place, rounds in which the simulated operator also removes or moves
    an earlier object, e.g. "remove@2,move@4" (bad input for the labeler to catch)."""

    robot: str = "sim"
    camera: str = "sim"
    workcell: str = "shelf_bin"
    workcell_id: str = ""
    grid: str = "full"
    objects: list[str] = field(default_factory=list)
    rounds: int = 1
    auto_place: bool = False
    seed: int = 0
    robot_options: dict[str, Any] = field(default_factory=dict)
    camera_options: dict[str, Any] = field(default_factory=dict)
    hand_eye: str = ""
    intrinsics: str = ""
    workcell_pose: str = ""
    checks: CheckConfig = field(default_factory=CheckConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)
    inject: str = ""
    clutter: bool = False
    operator_mistakes: str = ""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CollectConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SessionError(f"unknown [collect] key(s) {unknown}; known: {sorted(known)}")
        d = dict(d)
        for key, kind in _NESTED.items():
            if isinstance(d.get(key), dict):
                d[key] = kind.from_dict(d[key])
        return cls(**d)

    def round_objects(self) -> list[str]:
        """Object placed in each round, in round order (clutter: each object once)."""
        if self.clutter:
            return list(self.objects)
        return [name for name in self.objects for _ in range(self.rounds)]


def load_config_file(
    path: Path, robot: str | None = None, camera: str | None = None
) -> CollectConfig:
    """Read [collect] and the [robot.<type>] / [camera.<type>] sections of a TOML file;
    `robot` / `camera` (the command line's) choose the sections over [collect]'s."""
    path = Path(path)
    data = read_toml(path, SessionError)
    cfg = CollectConfig.from_dict(dict(data.get("collect", {})))
    cfg.robot, cfg.camera = robot or cfg.robot, camera or cfg.camera
    cfg.robot_options = {**data.get("robot", {}).get(cfg.robot, {}), **cfg.robot_options}
    cfg.camera_options = {**data.get("camera", {}).get(cfg.camera, {}), **cfg.camera_options}
    return cfg

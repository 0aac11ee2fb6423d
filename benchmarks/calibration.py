"""`robolabel bench calibration`: the whole calibration of a simulated rig against its truth.

The simulated rig differs from every nominal value the toolkit would otherwise assume: a
camera with its own focal lengths, principal point and lens distortion, mounted a few mm and
degrees off the default mount, over a workcell 15 mm and 1.6 degrees away from the kind's
default pose; the sensor model's noise and the arm's repeatability (0.03 mm) are on. Then,
as a person would:

1. stations: the arm moves the camera through the calibration stations around the board
   lying in the workcell (robot_io.sim.board), planned from a start pose 0.45 m in front of
   where the board nominally lies (a person jogs the arm there);
2. intrinsics: cv2.calibrateCamera from the station images;
3. hand-eye: every cv2.calibrateHandEye method on the stations, with those intrinsics;
4. workcell: a session collected with the hand-eye and camera files, its background
   registered to the simulator's workcell model (`calibrate workcell`);
5. labels: the same session (same seed: same placements) collected with the calibrated
   files (hand-eye, camera, workcell pose), with the truth, and with the nominal values a
   rig would have without calibrating (the default mount, an F200's intrinsics without
   distortion, the kind's default workcell pose), each labeled; the mean fused IoU against
   the simulator's exact masks is compared (the nominal row shows how much the labels
   depend on calibration at all).

Errors are absolute: |estimate / truth - 1| for focal lengths, pixels for the principal
point, mm and degrees for poses.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.board import BoardSpec
from calibration.hand_eye import default_T_tool_camera
from calibration.hand_eye_file import write_hand_eye_file
from calibration.intrinsics import write_camera_file
from calibration.procedures import (
    hand_eye_from_run,
    images_of_run,
    intrinsics_from_images,
    run_stations,
)
from calibration.workcell import write_workcell_pose_file
from collector.config import CollectConfig
from collector.runner import collect
from datasets.workcell_pose import calibrate_session_workcell, session_spread
from robot_io.poses import make_pose, rotation_angle
from robot_io.sim.arm import SimArm
from robot_io.sim.camera import SimCamera
from robot_io.types import Intrinsics, WorkcellSpec

TARGETS = {
    "intrinsics.fx_rel_err": 0.002,
    "intrinsics.fy_rel_err": 0.002,
    "intrinsics.cx_err_px": 1.0,
    "intrinsics.cy_err_px": 1.0,
    "hand_eye.t_err_mm": 1.0,
    "hand_eye.r_err_deg": 0.1,
    "workcell.t_err_mm": 2.0,
    "workcell.r_err_deg": 0.2,
    # the labels a user trains on: the frames both sessions accept, paired by view (the mean
    # over every frame, fused_iou_diff, also counts the rejected frames of a transparent
    # object, whose IoU swings by 0.5 with a sub-millimetre change of the camera pose)
    "session.accepted_iou_diff": 0.01,
}
TRUE_CAMERA = dict(
    fx=612.4, fy=613.1, cx=322.6, cy=237.3, dist=(0.06, -0.12, 0.0008, -0.0006, 0.04)
)
MOUNT_OFFSET = ([3.5, -5.0, 2.5], [1.0, -0.7, 1.6])  # mm, deg (xyz) in the camera frame
WORKCELL_OFFSET = ([12.0, -8.0, 5.0], [0.4, -0.3, 1.5])  # mm, deg (xyz) in the workcell frame
OBJECTS = ("crayola_box", "envelope", "soda_can", "water_bottle")


def _offset(mm_deg: tuple[list[float], list[float]]) -> np.ndarray:
    t, r = mm_deg
    return make_pose(Rotation.from_euler("xyz", r, degrees=True).as_matrix(), np.array(t) / 1000)


def _pose_err(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    return (
        float(np.linalg.norm(T[:3, 3] - truth[:3, 3])) * 1000,
        float(np.rad2deg(rotation_angle(T, truth))),
    )


def truth(workcell: str) -> dict[str, Any]:
    """The simulated rig's true camera, mount and workcell pose."""
    K = Intrinsics(640, 480, TRUE_CAMERA["fx"], TRUE_CAMERA["fy"], TRUE_CAMERA["cx"],
                   TRUE_CAMERA["cy"], TRUE_CAMERA["dist"])  # fmt: skip
    spec = WorkcellSpec.default(workcell)
    return {
        "intrinsics": K,
        "mount": default_T_tool_camera() @ _offset(MOUNT_OFFSET),
        "T_world_workcell": spec.T_world_workcell @ _offset(WORKCELL_OFFSET),
    }


def sim_camera_options(t: dict[str, Any], workcell: str, seed: int, board: dict | None) -> dict:
    K = t["intrinsics"]
    opts = {
        "workcell": workcell, "seed": seed, "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy,
        "dist": list(K.dist), "mount": t["mount"].tolist(),
        "workcell_pose": t["T_world_workcell"].tolist(),
    }  # fmt: skip
    if board is not None:
        opts["board"] = board
    return opts


def start_pose(workcell: str, spec: BoardSpec) -> np.ndarray:
    """(4, 4) T_world_tool that puts the camera (default mount) 0.45 m in front of the board
    at its default place in the nominal workcell: where a person would jog the arm."""
    from robot_io.poses import invert, look_at
    from robot_io.sim.board import default_board_pose

    wc = WorkcellSpec.default(workcell)
    T_wb = wc.T_world_workcell @ default_board_pose(wc, spec.size_m)
    w, h = spec.size_m
    center = T_wb[:3, :3] @ [w / 2, h / 2, 0.0] + T_wb[:3, 3]
    T_wc = look_at(center - 0.45 * T_wb[:3, 2], center, -T_wb[:3, 1])
    return T_wc @ invert(default_T_tool_camera())


def _json_file(path: Path, record: dict[str, Any]) -> Path:
    path.write_text(json.dumps(record))
    return path


def bench_calibration(
    seed: int = 0,
    workcell: str = "tote",
    objects: list[str] | None = None,
    grid: str = "full",
    label: bool = True,
    workdir: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the calibration of a simulated rig and score it against the truth (see the module
    docstring); label=False skips step 5 (the two labeled sessions)."""
    say = progress or (lambda message: None)
    t_true = truth(workcell)
    spec = BoardSpec()
    seconds: dict[str, float] = {}
    out: dict[str, Any] = {"workcell_kind": workcell, "seed": seed, "board": spec.describe()}
    with tempfile.TemporaryDirectory(prefix="robolabel-bench-calib-", dir=workdir) as tmp:
        tmp = Path(tmp)
        # 1. stations
        say("stations: the arm moves the camera around the board")
        t0 = time.perf_counter()
        cam = SimCamera(**sim_camera_options(t_true, workcell, seed, spec.to_dict()))
        arm = SimArm(seed=seed)
        with arm, cam:
            cam.follow(arm, default_T_tool_camera())
            run = run_stations(
                arm, cam, spec, tmp / "stations", default_T_tool_camera(), cam.intrinsics,
                start_pose=start_pose(workcell, spec), settle=lambda a: a.tool_pose(),
            )  # fmt: skip
        seconds["stations"] = time.perf_counter() - t0
        out["stations"] = len(run.journaled())
        # 2. intrinsics
        say("intrinsics: calibrateCamera")
        t0 = time.perf_counter()
        intr = intrinsics_from_images(images_of_run(run), spec)
        seconds["intrinsics"] = time.perf_counter() - t0
        K, Kt = intr.intrinsics, t_true["intrinsics"]
        out["intrinsics"] = {
            "fx_rel_err": abs(K.fx / Kt.fx - 1), "fy_rel_err": abs(K.fy / Kt.fy - 1),
            "cx_err_px": abs(K.cx - Kt.cx), "cy_err_px": abs(K.cy - Kt.cy),
            "rms_px": intr.rms_px, "coverage": intr.coverage, "images": len(intr.per_image),
            "estimate": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "dist": list(K.dist)},
            "truth": {"fx": Kt.fx, "fy": Kt.fy, "cx": Kt.cx, "cy": Kt.cy, "dist": list(Kt.dist)},
        }  # fmt: skip
        camera_file = tmp / "camera.json"
        write_camera_file(camera_file, intr)
        # 3. hand-eye
        say("hand-eye: every calibrateHandEye method")
        t0 = time.perf_counter()
        he = hand_eye_from_run(run, K)
        seconds["hand_eye"] = time.perf_counter() - t0
        t_mm, r_deg = _pose_err(he.T_tool_camera, t_true["mount"])
        methods = {}
        for m, v in he.methods.items():
            mt, mr = _pose_err(v["T_tool_camera"], t_true["mount"])
            methods[m] = {"t_err_mm": mt, "r_err_deg": mr, "held_out_mm": v["held_out_mm"]}
        out["hand_eye"] = {
            "t_err_mm": t_mm, "r_err_deg": r_deg, "method": he.method, "methods": methods,
            "max_residual_mm": he.max_residual[0], "max_residual_deg": he.max_residual[1],
        }  # fmt: skip
        hand_eye_file = tmp / "hand_eye.json"
        write_hand_eye_file(hand_eye_file, he)
        # 4. workcell, from a session collected with the calibrated hand-eye and camera
        say("workcell: a background pass, registered")
        t0 = time.perf_counter()
        cam_opts = sim_camera_options(t_true, workcell, seed, None)
        cfg = CollectConfig(
            workcell=workcell, grid="full", objects=[objects[0] if objects else OBJECTS[0]],
            auto_place=True, seed=seed, camera_options=dict(cam_opts),
            hand_eye=str(hand_eye_file), intrinsics=str(camera_file),
        )  # fmt: skip
        collect(cfg, tmp / "session-workcell")
        wc = calibrate_session_workcell(tmp / "session-workcell", "sim")
        seconds["workcell"] = time.perf_counter() - t0
        wt, wr = _pose_err(wc.fit.T_world_workcell, t_true["T_world_workcell"])
        out["workcell"] = {
            "t_err_mm": wt, "r_err_deg": wr, "fitness": wc.fit.fitness, "rmse_mm": wc.fit.rmse_mm,
            "how": wc.fit.how, "moved_mm": wc.fit.correction_mm, "moved_deg": wc.fit.correction_deg,
        }  # fmt: skip
        out["spread"] = {"calibrated": _spread_figures(wc.spread)}
        workcell_file = tmp / "workcell.json"
        write_workcell_pose_file(workcell_file, wc.record)
        # 5. the same session with the calibrated files and with the truth, labeled
        if label:
            truth_he = _json_file(
                tmp / "truth_hand_eye.json",
                {"schema": "robolabel.hand_eye/1", "T_tool_camera": t_true["mount"].tolist()},
            )
            truth_cam = _json_file(
                tmp / "truth_camera.json",
                {
                    "schema": "robolabel.camera/1",
                    "width": Kt.width,
                    "height": Kt.height,
                    "K": Kt.K.tolist(),
                    "dist": list(Kt.dist),
                },
            )
            truth_wc = _json_file(
                tmp / "truth_workcell.json",
                {
                    "schema": "robolabel.workcell_pose/1",
                    "kind": workcell,
                    "T_world_workcell": t_true["T_world_workcell"].tolist(),
                },
            )
            F200 = Intrinsics.f200_like()
            nominal = (
                _json_file(tmp / "nominal_hand_eye.json", {
                    "schema": "robolabel.hand_eye/1",
                    "T_tool_camera": default_T_tool_camera().tolist()}),
                _json_file(tmp / "nominal_camera.json", {
                    "schema": "robolabel.camera/1", "width": F200.width, "height": F200.height,
                    "K": F200.K.tolist(), "dist": list(F200.dist)}),
                None,
            )  # fmt: skip
            scores = {}
            t0 = time.perf_counter()
            for name, files in (
                ("truth", (truth_he, truth_cam, truth_wc)),
                ("calibrated", (hand_eye_file, camera_file, workcell_file)),
                ("nominal", nominal),
            ):
                say(f"labels: collecting and labeling the session with the {name} files")
                cfg = CollectConfig(
                    workcell=workcell, grid=grid, objects=list(objects or OBJECTS),
                    auto_place=True, seed=seed + 1, camera_options=dict(cam_opts),
                    hand_eye=str(files[0]), intrinsics=str(files[1]),
                    workcell_pose=str(files[2]) if files[2] else "",
                )  # fmt: skip
                session = collect(cfg, tmp / f"session-{name}")
                scores[name] = _fused_iou(session.path)
                out["spread"][name] = _spread_figures(session_spread(session))
            seconds["labels"] = time.perf_counter() - t0
            both = [
                k for k, (_, ok) in scores["truth"]["per_frame"].items()
                if ok and scores["calibrated"]["per_frame"].get(k, (0.0, False))[1]
            ]  # fmt: skip
            acc = {
                name: float(np.mean([scores[name]["per_frame"][k][0] for k in both]))
                if both else float("nan")
                for name in ("truth", "calibrated")
            }  # fmt: skip
            out["session"] = {
                "accepted_iou_truth": acc["truth"],
                "accepted_iou_calibrated": acc["calibrated"],
                "accepted_iou_diff": abs(acc["truth"] - acc["calibrated"]),
                "accepted_frames": len(both),
                "fused_iou_truth": scores["truth"]["mean"],
                "fused_iou_calibrated": scores["calibrated"]["mean"],
                "fused_iou_diff": abs(scores["truth"]["mean"] - scores["calibrated"]["mean"]),
                "fused_iou_nominal": scores["nominal"]["mean"],
                "frames": scores["truth"]["frames"],
                "grid": grid,
                "objects": list(objects or OBJECTS),
            }
    out["seconds"] = {k: round(v, 1) for k, v in seconds.items()}
    out["targets"] = check_targets(out)
    return out


def _spread_figures(s) -> dict[str, Any]:
    return {
        "max_mm": s.max_mm, "median_mm": s.median_mm,
        "mount_offset_mm": s.mount_offset_norm_mm, "warnings": s.warnings(),
    }  # fmt: skip


def _fused_iou(path: Path) -> dict[str, Any]:
    """Mean fused IoU of a session's object frames against the simulator's masks."""
    from benchmarks.accuracy import score_session
    from labeler.config import LabelerConfig

    scores = score_session(path, "calibration", 0, LabelerConfig())
    ious = [f.iou["fused"] for f in scores]
    return {
        "mean": float(np.mean(ious)) if ious else float("nan"),
        "frames": len(ious),
        "per_frame": {(f.pass_name, f.view): (f.iou["fused"], f.accepted) for f in scores},
    }


def _get(result: dict[str, Any], dotted: str) -> float | None:
    v: Any = result
    for k in dotted.split("."):
        if not isinstance(v, dict) or k not in v:
            return None
        v = v[k]
    return float(v)


def check_targets(result: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Every target of the issue: {key: {"value", "bound", "met"}} (keys not measured are
    left out)."""
    out = {}
    for key, bound in TARGETS.items():
        v = _get(result, key)
        if v is not None:
            out[key] = {"value": v, "bound": bound, "met": bool(v <= bound)}
    return out

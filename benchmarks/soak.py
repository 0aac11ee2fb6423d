"""`robolabel bench soak`: many simulated captures under random faults and kills; nothing lost.

Sessions of the simulated shelf bin (full 15-view grid, three object rounds, the closing
drift check: 63 captures each) are collected by `robolabel collect --inject SPEC` in child
processes, until `captures` captures are journaled. Every session gets frame faults at
random (drop, stall, blur, black, nodepth per camera read), a camera disconnect and a
protective stop at random captures, and a kill (SIGKILL mid-capture, after its files, before
its journal line) or a full disk (part way through a capture's files) or both. A run that
ends with an injected stop is resumed with `robolabel collect --resume` until the session
is complete. Then every session is verified against its plan and the simulator's record of
what it injected (gt/faults.jsonl):

    captures         journaled captures, all sessions
    faults_injected  faults injected (gt/faults.jsonl rows)
    lost             planned (pass, view) with no journal line and no journaled skip
    repeated         (pass, view) journaled more than once
    corrupt          journaled files whose sha256 differs or that do not decode, and
                     unreadable journal lines
    resumes          `--resume` runs (each after a kill or a full disk)
    recaptured       frames re-captured after a failed check (reasons in the journal)
    unreported       injected bad frames (stall, blur, black, nodepth) that were journaled
                     as if good (must be 0: each is re-captured, or its view skipped)
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from calibration.grids import ViewpointGrid
from collector.config import CollectConfig
from collector.inject import read_fault_log
from collector.runner import Plan
from datasets.errors import SessionError
from datasets.session import Capture, Session

ROUNDS_OBJECTS = ("crayola_box", "kraft_box", "soda_can", "dice", "white_box", "cracker_box")
RATES = {"drop": 0.02, "stall": 0.02, "blur": 0.02, "black": 0.01, "nodepth": 0.01}
BAD_FRAMES = ("stall", "blur", "black", "nodepth")
CAPTURES_PER_SESSION = 15 * 4 + 3
MAX_RUNS = 12  # runs of one session (the first and its resumes) before it counts as failed


def session_spec(rng: np.random.Generator, index: int) -> str:
    """The injected faults of one session: rates, a disconnect, a protective stop, and a
    kill or a full disk (both in every third session)."""
    picks = rng.choice(np.arange(2, CAPTURES_PER_SESSION + 1), size=4, replace=False)
    items = [f"{k}={p:g}" for k, p in RATES.items()]
    items += [f"disconnect@{picks[0]}", f"estop@{picks[1]}"]
    stops = ["kill", "enospc"] if index % 3 == 2 else [("kill", "enospc")[index % 2]]
    items += [f"{kind}@{at}" for kind, at in zip(stops, picks[2:], strict=False)]
    return ",".join(items)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "robolabel", *args]


def _run(cmd: list[str], log: Path) -> int:
    with open(log, "ab") as f:
        f.write(("$ " + " ".join(cmd[2:]) + "\n").encode())
        f.flush()
        proc = subprocess.run(cmd, stdout=f, stderr=f, stdin=subprocess.DEVNULL, check=False)
    return proc.returncode


def collect_session(out: Path, spec: str, seed: int, objects: list[str]) -> dict[str, Any]:
    """Collect one session to the end, resuming after each injected stop."""
    log = out.with_suffix(".log")
    env_args = ("--grid", "full", "--auto-place", "--seed", str(seed))
    cmd = _cli("collect", "--out", str(out), "--objects", ",".join(objects), *env_args,
               "--inject", spec)  # fmt: skip
    runs = {"resumes": 0, "killed": 0, "disk_full": 0, "failed": 0}
    code = _run(cmd, log)
    while code != 0 and runs["resumes"] < MAX_RUNS:
        tail = log.read_text(errors="replace")[-2000:]
        if code == -signal.SIGKILL:
            runs["killed"] += 1
        elif "disk full" in tail:
            runs["disk_full"] += 1
        else:
            runs["failed"] += 1  # a stop that no injected fault explains
            break
        runs["resumes"] += 1
        code = _run(_cli("collect", "--resume", str(out)), log)
    runs["complete"] = code == 0
    return runs


def verify_session(path: Path) -> dict[str, int]:
    """Compare a finished session with its plan and its injected faults (module doc)."""
    out = Counter()
    rows, unreadable = [], 0
    for line in (path / "journal.jsonl").read_bytes().split(b"\n"):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except ValueError:
                unreadable += 1
    meta = json.loads((path / "session.json").read_text())
    cfg = CollectConfig.from_dict(meta["collect"])
    plan = Plan.from_config(cfg, ViewpointGrid.from_dict(meta["grid"]))
    expected = {(p, v) for p, _, views in plan.passes for v in views}
    lines = Counter((r["pass"], r["view"]) for r in rows if "event" not in r)
    skipped = {(r["pass"], r["view"]) for r in rows if r.get("event") == "skip"}
    out["captures"] = sum(lines.values())
    out["repeated"] = sum(n - 1 for n in lines.values() if n > 1)
    out["lost"] = len(expected - set(lines) - skipped)
    out["skipped"] = len(skipped)
    out["corrupt"] = unreadable
    first: dict[tuple[str, int], Capture] = {}
    for r in rows:  # the first line of each (pass, view), as the archive would keep it
        if "event" not in r:
            first.setdefault((r["pass"], r["view"]), Capture.from_json(r))
    session = Session(path, meta, first)
    kept: dict[int, float] = {}
    for cap in session.captures():
        try:
            session.read_frame(cap, verify=True)
        except SessionError:
            out["corrupt"] += 1
        out["recaptured"] += len(cap.extra.get("recaptured", []))
        kept[int(cap.extra.get("capture", -1))] = float(cap.extra.get("timestamp", -1.0))
    faults = read_fault_log(path)
    out["faults_injected"] = len(faults)
    for f in faults:
        out[f"injected_{f['kind']}"] += 1
        bad = f["kind"] in BAD_FRAMES and "timestamp" in f
        if bad and kept.get(int(f["capture"])) == float(f["timestamp"]):
            out["unreported"] += 1
    return dict(out)


def bench_soak(
    captures: int = 1000, seed: int = 0, workdir: Path | None = None, progress: Any = None
) -> dict[str, Any]:
    """Collect sessions under faults until `captures` captures; verify; the figures."""
    rng = np.random.default_rng(seed)
    n_sessions = max(1, -(-captures // CAPTURES_PER_SESSION))
    totals: Counter = Counter()
    sessions = []
    t0, c0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    with tempfile.TemporaryDirectory(prefix="robolabel-soak-", dir=workdir) as tmp:
        for i in range(n_sessions):
            out = Path(tmp) / f"s{i:03d}"
            spec = session_spec(rng, i)
            objects = [str(o) for o in rng.choice(ROUNDS_OBJECTS, size=3, replace=False)]
            if progress:
                progress(f"session {i + 1}/{n_sessions}: {spec}")
            runs = collect_session(out, spec, seed * 1000 + i, objects)
            figures = verify_session(out)
            totals.update(figures)
            totals.update({k: int(v) for k, v in runs.items() if k != "complete"})
            totals["incomplete"] += not runs["complete"]
            sessions.append({"spec": spec, **runs, **figures})
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    keys = ("captures", "faults_injected", "lost", "repeated", "corrupt", "resumes",
            "recaptured", "unreported", "skipped", "killed", "disk_full", "failed",
            "incomplete")  # fmt: skip
    result: dict[str, Any] = {k: int(totals.get(k, 0)) for k in keys}
    result["injected"] = {k[len("injected_") :]: v for k, v in sorted(totals.items())
                          if k.startswith("injected_")}  # fmt: skip
    result["sessions"] = sessions
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    result["cpu_s"] = round(c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime, 1)
    result["load_average"] = list(os.getloadavg())
    result["ok"] = (
        result["lost"] == result["repeated"] == result["corrupt"] == 0
        and result["unreported"] == result["failed"] == result["incomplete"] == 0
    )
    return result

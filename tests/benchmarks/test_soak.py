"""`robolabel bench soak`: the verification can fail, and a short soak passes it."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from benchmarks.soak import bench_soak, verify_session
from collector.runner import collect_sim_session
from robolabel import app


def test_verification_sees_lost_repeated_corrupt_and_unreported(tmp_path):
    out = collect_sim_session(tmp_path / "s", objects=["crayola_box"], grid="five", seed=1)
    clean = verify_session(out)
    assert clean["captures"] == 13 and clean["lost"] == clean["repeated"] == 0
    assert clean["corrupt"] == 0 and clean.get("unreported", 0) == 0

    journal = out / "journal.jsonl"
    lines = journal.read_text().splitlines()
    rows = [json.loads(x) for x in lines]
    (out / "gt").mkdir(exist_ok=True)
    kept = rows[3]  # pretend the simulator had injected a black frame that was journaled
    (out / "gt" / "faults.jsonl").write_text(json.dumps(
        {"kind": "black", "capture": kept["capture"], "timestamp": kept["timestamp"]}) + "\n")  # fmt: skip
    color = out / rows[5]["files"]["color"]
    data = bytearray(color.read_bytes())
    data[100] ^= 0xFF
    color.write_bytes(bytes(data))
    captures = [i for i, r in enumerate(rows) if "event" not in r]
    last = captures[-1]
    keep = [x for i, x in enumerate(lines) if i not in (2, last)]
    journal.write_text("\n".join([*keep[:2], lines[1], *keep[2:]]) + "\n")  # dup line 1
    bad = verify_session(out)
    assert bad["repeated"] == 1 and bad["lost"] == 2  # line 2 and the last capture are gone
    assert bad["corrupt"] >= 1 and bad["unreported"] == 1


@pytest.mark.slow  # about two minutes: three sessions of 63 captures in child processes
def test_soak_loses_nothing(tmp_path):
    r = bench_soak(captures=150, seed=1, workdir=tmp_path)
    figures = {k: v for k, v in r.items() if k != "sessions"}
    assert r["captures"] == 3 * 63, figures
    assert r["lost"] == r["repeated"] == r["corrupt"] == 0, figures
    assert r["unreported"] == r["failed"] == r["incomplete"] == 0, r["sessions"]
    assert r["faults_injected"] >= 20 and r["resumes"] >= 1 and r["killed"] >= 1, figures
    assert r["recaptured"] >= 5 and r["ok"], figures


def test_bench_soak_cli_rejects_zero_captures():
    result = CliRunner().invoke(app, ["bench", "soak", "--captures", "0"])
    assert result.exit_code == 2 and "expected >= 1 captures" in result.output

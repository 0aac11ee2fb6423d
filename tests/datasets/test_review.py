"""The review report: statistics, links, errors, and the page in a real headless Chromium.

The session is synthetic (Session.create + write_capture, 160x120 frames with simulator
ground truth) with a hand-written labels run that follows labels_format.md: masks shifted
against the ground truth by known amounts, so every IoU has an exact expected value.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import struct
import subprocess
import time
import urllib.request
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from datasets.atomic import atomic_write_json
from datasets.errors import SessionError
from datasets.overlay import OVERLAY_ALPHA, PALETTE, REJECTED_RGB, contact_sheet, overlay
from datasets.png import write_png
from datasets.review import build_report
from datasets.session import Session, round_pass
from robot_io.poses import make_pose
from robot_io.types import Intrinsics, RGBDFrame

W, H = 160, 120
GRAY = (110, 110, 110)
BOX_RGB = (200, 150, 90)
GT_BOX = (50, 40, 60, 40)  # x, y, w, h of the object in every frame
VIEWS = [0, 1, 2]
# (round, view) -> x shift of the labeled mask against gt; None = no label.json written
SHIFTS = {(0, 0): 0, (0, 1): 6, (0, 2): 12, (1, 0): 0, (1, 1): None, (1, 2): 3}
REJECTED = {(0, 2): "agreement_iou 0.42 < 0.60 between the 2D and 3D masks"}
QUALITY = {(0, 0): 0.95, (0, 1): 0.85, (0, 2): 0.30, (1, 0): 0.90, (1, 2): 0.80}
OBJECTS = ["crayola_box", "expo_markers"]


def _box_mask(shift: int = 0) -> np.ndarray:
    x, y, w, h = GT_BOX
    m = np.zeros((H, W), np.uint8)
    m[y : y + h, x + shift : x + shift + w] = 1
    return m


def _expected_iou(shift: int) -> float:
    w, h = GT_BOX[2], GT_BOX[3]
    inter = (w - shift) * h
    return inter / (2 * w * h - inter)


def make_session(
    root: Path, with_labels: bool = True, run: str = "run-a", created: str = "2025-01-01T10:00:00"
) -> Session:
    K = Intrinsics(W, H, 150.0, 150.0, W / 2 - 0.5, H / 2 - 0.5)
    meta = {
        "workcell": {"kind": "shelf_bin", "id": "bin_B", "T_world_workcell": np.eye(4).tolist()},
        "camera": {"model": "sim", "serial": "0", "width": W, "height": H, "K": K.K.tolist()},
        "T_tool_camera": np.eye(4).tolist(),
        "grid": {"name": "test", "viewpoints": [{"id": v} for v in VIEWS]},
        "objects": OBJECTS,
        "simulated": True,
    }
    s = Session.create(root, meta)
    rng = np.random.default_rng(0)
    depth = np.full((H, W), 0.6, np.float32)
    for v in VIEWS:
        bg = np.empty((H, W, 3), np.uint8)
        bg[:] = GRAY
        bg = np.clip(bg.astype(int) + rng.integers(-3, 4, bg.shape), 0, 255).astype(np.uint8)
        s.write_capture(
            "background", v, RGBDFrame(bg, depth, K, make_pose(t=[0.1 * v, 0, 0])), None
        )
    for r, name in enumerate(OBJECTS):
        s.write_round(round_pass(r), [{"name": name}], note=f"synthetic round {r}")
        for v in VIEWS:
            color = np.empty((H, W, 3), np.uint8)
            color[:] = GRAY
            gt = _box_mask()
            color[gt == 1] = BOX_RGB
            frame = RGBDFrame(
                color, depth, K, make_pose(t=[0.1 * v, 0, 0]), ground_truth={"mask": gt}
            )
            s.write_capture(round_pass(r), v, frame, None)
    if with_labels:
        write_labels_run(s, run, created)
    return s


def write_labels_run(s: Session, run: str, created: str) -> None:
    config = {"pipeline": "synthetic"}
    atomic_write_json(
        s.labels_root() / run / "run.json",
        {
            "run": run,
            "labeler_version": "0.1.0",
            "created": created,
            "config": config,
            "config_hash": "ab" * 32,
            "background_model": {},
        },
    )
    for (r, v), shift in SHIFTS.items():
        if shift is None:
            continue
        cap = s.get(round_pass(r), v)
        d = s.label_dir(run, cap)
        mask = _box_mask(shift)
        write_png(d / "mask.png", mask)
        write_png(d / "confidence.png", np.full((H, W), 255, np.uint8))
        atomic_write_json(
            d / "label.json",
            {
                "pass": round_pass(r),
                "view": v,
                "accepted": (r, v) not in REJECTED,
                "quality": QUALITY[(r, v)],
                "reason": REJECTED.get((r, v)),
                "objects": [{"value": 1, "name": OBJECTS[r], "pixels": int(mask.sum())}],
                "stats": {},
                "timing_ms": {},
                "provenance": {
                    "labeler_version": "0.1.0",
                    "config_hash": "ab" * 32,
                    "inputs": {"color": cap.sha256["color"], "depth": cap.sha256["depth"]},
                },
            },
        )


@pytest.fixture
def session(tmp_path: Path) -> Session:
    return make_session(tmp_path / "s1")


# ---- overlay and contact sheet -----------------------------------------------------------


def test_overlay_tints_mask_pixels_only_and_fades_with_confidence():
    color = np.full((40, 50, 3), 100, np.uint8)
    mask = np.zeros((40, 50), np.uint8)
    mask[10:30, 10:20] = 1
    mask[10:30, 30:45] = 2
    out = overlay(color, mask, outline=0)
    for k, region in ((1, out[12:28, 12:18]), (2, out[12:28, 32:43])):
        want = np.rint(100 * (1 - OVERLAY_ALPHA) + np.array(PALETTE[k - 1]) * OVERLAY_ALPHA)
        assert np.abs(region.reshape(-1, 3) - want).max() <= 1
    assert (out[mask == 0] == 100).all()
    conf = np.zeros((40, 50), np.uint8)
    faded = overlay(color, mask, conf, outline=0)
    d_full = np.abs(out[mask == 1].astype(int) - 100).mean()
    d_faded = np.abs(faded[mask == 1].astype(int) - 100).mean()
    assert 0.2 * d_full < d_faded < 0.5 * d_full
    outlined = overlay(color, mask)
    assert tuple(outlined[10, 15]) == PALETTE[0]  # the border row is drawn in full colour
    assert (outlined[mask == 0] == 100).all()
    with pytest.raises(SessionError, match="mask is 49x40 but color is 50x40"):
        overlay(color, mask[:, :49])


def test_contact_sheet_places_tiles_in_rows():
    tiles = [np.full((20, 30, 3), 40 * i, np.uint8) for i in range(5)]
    sheet = contact_sheet(
        tiles, cols=3, captions=[f"t{i}" for i in range(5)], gap=2, caption_height=10
    )
    assert sheet.shape == (2 + 2 * (20 + 10 + 2), 2 + 3 * (30 + 2), 3)
    assert (sheet[2:22, 2:32] == 0).all() and (sheet[2:22, 34:64] == 40).all()
    assert (sheet[34:54, 34:64] == 160).all()  # tile 4: second row, second column
    assert (sheet[34:54, 66:96] == 255).all()  # empty cell stays background
    with pytest.raises(SessionError, match="one caption per image"):
        contact_sheet(tiles, 3, ["x"])


# ---- the report's content ----------------------------------------------------------------


def test_report_statistics_and_iou_against_ground_truth(session: Session, tmp_path: Path):
    index = build_report(session.path, tmp_path / "report")
    assert index == tmp_path / "report" / "index.html"
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["run"] == "run-a" and summary["ground_truth"] is True
    s = summary["session_stats"]
    assert (s["frames"], s["labeled"], s["accepted"], s["rejected"], s["unlabeled"]) == (
        6,
        5,
        4,
        1,
        1,
    )
    assert s["mean_quality"] == pytest.approx(np.mean(list(QUALITY.values())))
    accepted = [k for k in QUALITY if k not in REJECTED]
    assert s["mean_quality_accepted"] == pytest.approx(np.mean([QUALITY[k] for k in accepted]))
    assert s["mean_iou_accepted"] == pytest.approx(
        np.mean([_expected_iou(SHIFTS[k]) for k in accepted])
    )
    assert s["mean_iou_labeled"] == pytest.approx(
        np.mean([_expected_iou(SHIFTS[k]) for k in QUALITY])
    )

    frames = {(f["pass"], f["view"]): f for f in summary["frames"]}
    assert frames[("round-000", 1)]["iou"]["crayola_box"] == pytest.approx(_expected_iou(6))
    assert frames[("round-000", 2)]["status"] == "rejected"
    assert frames[("round-000", 2)]["reason"] == REJECTED[(0, 2)]
    assert frames[("round-001", 1)]["status"] == "unlabeled"
    assert frames[("round-001", 0)]["pixels"] == {"expo_markers": 60 * 40}

    crayola, expo = summary["objects"]["crayola_box"], summary["objects"]["expo_markers"]
    assert (crayola["frames"], crayola["accepted"], crayola["rejected"]) == (3, 2, 1)
    assert crayola["mean_quality"] == pytest.approx((0.95 + 0.85 + 0.30) / 3)
    assert (expo["frames"], expo["labeled"], expo["accepted"]) == (3, 2, 2)
    assert expo["mean_iou_accepted"] == pytest.approx((1.0 + _expected_iou(3)) / 2)

    page = index.read_text()
    assert "rejected: agreement_iou 0.42 &lt; 0.60 between the 2D and 3D masks" in page
    assert "not labeled by this run" in page
    assert f"{_expected_iou(6):.3f}" in page
    # the tiles are overlays: the accepted thumbnail holds the tint where the object is
    thumb = cv2.cvtColor(
        cv2.imread(str(tmp_path / "report" / frames[("round-000", 0)]["image"])), cv2.COLOR_BGR2RGB
    )
    x, y, w, h = GT_BOX
    want = np.array(BOX_RGB) * (1 - OVERLAY_ALPHA) + np.array(PALETTE[0]) * OVERLAY_ALPHA
    assert (
        np.abs(thumb[y + 5 : y + h - 5, x + 5 : x + w - 5].reshape(-1, 3).mean(0) - want).max() < 6
    )
    assert np.abs(thumb[5:30, 5:40].reshape(-1, 3).mean(0) - np.array(GRAY)).max() < 6


class _Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []
        self.tags: set[str] = set()

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.add(tag)
        self.links += [v for k, v in attrs if k in ("src", "href") and v]


def test_report_links_are_relative_and_resolve(session: Session, tmp_path: Path):
    out = tmp_path / "report"
    parser = _Links()
    parser.feed(build_report(session.path, out).read_text())
    assert "script" not in parser.tags
    files = [link for link in parser.links if not link.startswith("#")]
    assert len(files) >= 2 * 6 + 2  # per frame thumb + full image, per round a sheet
    for link in files:
        assert "://" not in link and not link.startswith(("/", "//")), link
        assert (out / link).is_file(), link
    anchors = [link[1:] for link in parser.links if link.startswith("#")]
    assert set(anchors) == {"round-000", "round-001"}


def test_default_run_is_the_newest_and_run_can_be_chosen(session: Session, tmp_path: Path):
    write_labels_run(session, "run-b", "2025-02-01T10:00:00")
    shutil.rmtree(session.labels_root() / "run-b" / "round-000" / "view-00")
    summary = lambda: json.loads((tmp_path / "r" / "summary.json").read_text())  # noqa: E731
    build_report(session.path, tmp_path / "r")
    assert summary()["run"] == "run-b" and summary()["session_stats"]["labeled"] == 4
    build_report(session.path, tmp_path / "r", run="run-a")  # overwrites its own report
    assert summary()["run"] == "run-a" and summary()["session_stats"]["labeled"] == 5
    with pytest.raises(SessionError, match=r"no labels run 'nope' .*runs: run-a, run-b"):
        build_report(session.path, tmp_path / "r", run="nope")


def test_session_without_labels_run_names_the_fix(tmp_path: Path):
    s = make_session(tmp_path / "bare", with_labels=False)
    with pytest.raises(SessionError) as e:
        build_report(s.path, tmp_path / "r")
    assert str(e.value) == f"no labels run in {s.path}; run `robolabel label {s.path}` first"


def test_refuses_a_folder_that_is_not_a_report(session: Session, tmp_path: Path):
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(SessionError, match="not a robolabel review report"):
        build_report(session.path, other)
    assert (other / "notes.txt").read_text() == "keep me"
    with pytest.raises(SessionError, match="inside the session"):
        build_report(session.path, session.path / "report")


def test_unreadable_and_stale_labels_are_shown_not_fatal(session: Session, tmp_path: Path):
    d = session.label_dir("run-a", session.get("round-001", 0))
    (d / "mask.png").write_bytes((d / "mask.png").read_bytes()[:40])  # truncated PNG
    label = json.loads((d.parent / "view-02" / "label.json").read_text())
    label["provenance"]["inputs"]["color"] = "0" * 64
    atomic_write_json(d.parent / "view-02" / "label.json", label)
    torn = session.label_dir("run-a", session.get("round-000", 1)) / "label.json"
    torn.write_text('{"pass": "round-000", "acc')
    summary = json.loads(
        (build_report(session.path, tmp_path / "r").parent / "summary.json").read_text()
    )
    frames = {(f["pass"], f["view"]): f for f in summary["frames"]}
    assert frames[("round-001", 0)]["has_mask"] is False
    assert "not a readable PNG" in frames[("round-001", 0)]["problems"][0]
    assert "stale label" in frames[("round-001", 2)]["problems"][0]
    assert frames[("round-000", 1)]["status"] == "unreadable"
    assert "label.json: not valid JSON" in frames[("round-000", 1)]["problems"][0]
    assert summary["session_stats"]["with_problems"] == 3
    page = (tmp_path / "r" / "index.html").read_text()
    assert "3 problem(s)" in page and "not a readable PNG" in page


def test_cli_review(session: Session, tmp_path: Path):
    from robolabel import app

    runner = CliRunner()
    res = runner.invoke(app, ["review", str(session.path), "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    assert "index.html" in res.output and "4 of 6 frames accepted" in res.output
    bare = make_session(tmp_path / "bare", with_labels=False)
    res = runner.invoke(app, ["review", str(bare.path), "--out", str(tmp_path / "r2")])
    assert res.exit_code == 1
    assert "no labels run in" in res.output and "robolabel label" in res.output
    assert "Traceback" not in res.output


# ---- a real headless browser -------------------------------------------------------------


def chromium_path() -> str:
    for name in (
        os.environ.get("ROBOLABEL_CHROMIUM"),
        "chromium",
        "chromium-browser",
        "/usr/bin/chromium",
    ):
        found = name and shutil.which(name)
        if found:
            return found
    pytest.fail(
        "chromium is not installed (looked for `chromium` and `chromium-browser` on PATH); "
        "the review report is tested in a real headless browser: run `make setup` "
        "(scripts/setup-system.sh installs Debian's chromium)"
    )


class CDP:
    """A minimal Chrome DevTools Protocol client over a stdlib WebSocket (RFC 6455)."""

    def __init__(self, ws_url: str):
        host_port, path = ws_url.removeprefix("ws://").split("/", 1)
        host, port = host_port.split(":")
        self.sock = socket.create_connection((host, int(port)), timeout=30)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET /{path} HTTP/1.1\r\nHost: {host_port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        assert head.startswith(b"HTTP/1.1 101"), head
        self.next_id = 0
        self.events: list[dict[str, Any]] = []

    def _recv_exact(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("DevTools socket closed")
            buf += chunk
        return buf

    def _recv_message(self) -> dict[str, Any]:
        parts = []
        while True:
            b0, b1 = self._recv_exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._recv_exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._recv_exact(8))[0]
            parts.append(self._recv_exact(n))
            if b0 & 0x80:  # FIN
                return json.loads(b"".join(parts))

    def send(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        payload = json.dumps({"id": self.next_id, "method": method, "params": params}).encode()
        mask = os.urandom(4)
        n = len(payload)
        header = bytes([0x81]) + (
            bytes([0x80 | n])
            if n < 126
            else bytes([0x80 | 126]) + struct.pack(">H", n)
            if n < 65536
            else bytes([0x80 | 127]) + struct.pack(">Q", n)
        )
        self.sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
        while True:
            msg = self._recv_message()
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def wait_event(self, method: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not any(e.get("method") == method for e in self.events):
            if time.monotonic() > deadline:
                raise TimeoutError(f"no {method} within {timeout} s")
            self.events.append(self._recv_message())


def load_in_chromium(
    page: Path, workdir: Path, width: int = 1400, height: int = 1000
) -> dict[str, Any]:
    """Open `page` (file://) in headless Chromium; return console errors, DOM facts and a
    full-page screenshot (RGB array), the page fully loaded."""
    exe = chromium_path()
    profile = workdir / "chromium-profile"
    profile.mkdir(parents=True, exist_ok=True)
    args = [
        exe,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={profile}",
        "--remote-debugging-port=0",
        f"--window-size={width},{height}",
        "--hide-scrollbars",
        "about:blank",
    ]
    proc = subprocess.Popen(
        args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 30
        while not (port_file.is_file() and len(port_file.read_text().splitlines()) >= 2):
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"chromium ({exe}) did not open its DevTools port (exit {proc.poll()})")
            time.sleep(0.05)
        port = int(port_file.read_text().splitlines()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            target = next(t for t in json.load(r) if t["type"] == "page")
        cdp = CDP(target["webSocketDebuggerUrl"])
        for domain in ("Runtime", "Log", "Page"):
            cdp.send(f"{domain}.enable")
        cdp.send("Page.navigate", url=page.resolve().as_uri())
        cdp.wait_event("Page.loadEventFired", timeout=30)
        dom = cdp.send(
            "Runtime.evaluate",
            returnByValue=True,
            expression="""JSON.stringify({
                text: document.body.innerText,
                images: [...document.images].map(i => ({src: i.getAttribute('src'),
                    ok: i.complete && i.naturalWidth > 0, r: i.getBoundingClientRect().toJSON(),
                    fig: i.closest('figure') ? i.closest('figure').className : ''})),
                scrollWidth: document.documentElement.scrollWidth,
                scrollHeight: document.documentElement.scrollHeight})""",
        )
        facts = json.loads(dom["result"]["value"])
        shot = cdp.send(
            "Page.captureScreenshot",
            format="png",
            captureBeyondViewport=True,
            clip={
                "x": 0,
                "y": 0,
                "width": facts["scrollWidth"],
                "height": facts["scrollHeight"],
                "scale": 1,
            },
        )
        # Drain late console events: let the page run a frame and its due timers, then read
        # everything it reported before answering (CDP sends events in order).
        cdp.send(
            "Runtime.evaluate",
            awaitPromise=True,
            expression="new Promise(r => requestAnimationFrame(() => setTimeout(r, 0)))",
        )
        png = base64.b64decode(shot["data"])
        (workdir / "screenshot.png").write_bytes(png)
        rgb = cv2.cvtColor(
            cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
        )
        errors = []
        for e in cdp.events:
            m, p = e.get("method"), e.get("params", {})
            if m == "Runtime.exceptionThrown":
                errors.append(
                    p["exceptionDetails"].get("exception", {}).get("description")
                    or p["exceptionDetails"]["text"]
                )
            elif m == "Runtime.consoleAPICalled" and p["type"] in ("error", "assert", "warning"):
                errors.append(
                    " ".join(str(a.get("value", a.get("description"))) for a in p["args"])
                )
            elif m == "Log.entryAdded" and p["entry"]["level"] in ("error", "warning"):
                errors.append(f"{p['entry']['text']} {p['entry'].get('url', '')}")
        cdp.sock.close()
        return {"errors": errors, "screenshot": rgb, **facts}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait()


def test_browser_check_catches_console_errors_and_broken_images(tmp_path: Path):
    """The harness itself can fail: a JS exception, console.error and a missing image."""
    bad = tmp_path / "bad.html"
    bad.write_text(
        '<!DOCTYPE html><html><body><img src="missing.png">'
        "<script>console.error('boom'); undefinedFunction();</script></body></html>"
    )
    got = load_in_chromium(bad, tmp_path)
    text = "\n".join(got["errors"])
    assert "boom" in text and "undefinedFunction" in text and "ERR_FILE_NOT_FOUND" in text, text
    assert got["images"][0]["ok"] is False


def _region(
    shot: np.ndarray, r: dict[str, float], fx0: float, fy0: float, fx1: float, fy1: float
) -> np.ndarray:
    """Pixels of the screenshot inside a fraction of an element's bounding rectangle."""
    x0, y0 = round(r["x"] + fx0 * r["width"]), round(r["y"] + fy0 * r["height"])
    x1, y1 = round(r["x"] + fx1 * r["width"]), round(r["y"] + fy1 * r["height"])
    return shot[y0:y1, x0:x1].reshape(-1, 3).astype(float)


def test_report_in_headless_chromium_shows_overlays(session: Session, tmp_path: Path):
    index = build_report(session.path, tmp_path / "report", thumb_width=128)  # thumbnails shrink
    got = load_in_chromium(index, tmp_path)
    assert got["errors"] == [], got["errors"]
    assert len(got["images"]) == 6 and all(i["ok"] for i in got["images"]), got["images"]
    assert "rejected: agreement_iou 0.42 < 0.60" in got["text"]
    assert "crayola_box" in got["text"] and "expo_markers" in got["text"]

    shot = got["screenshot"]
    x, y, w, h = GT_BOX
    tint = np.array(BOX_RGB) * (1 - OVERLAY_ALPHA) + np.array(PALETTE[0]) * OVERLAY_ALPHA
    by_src = {i["src"]: i for i in got["images"]}
    for src in ("frames/round-000/view-00.thumb.jpg", "frames/round-001/view-00.thumb.jpg"):
        r = by_src[src]["r"]
        assert r["width"] >= 128 and r["height"] >= 96, r  # shown at least at thumbnail size
        inside = _region(shot, r, (x + 8) / W, (y + 8) / H, (x + w - 8) / W, (y + h - 8) / H)
        assert np.abs(inside.mean(0) - tint).max() < 12, (src, inside.mean(0), tint)
        assert (np.abs(inside - tint).max(1) < 25).mean() > 0.95
        outside = _region(shot, r, 0.05, 0.05, 0.25, 0.25)
        assert np.abs(outside.mean(0) - np.array(GRAY)).max() < 12, (src, outside.mean(0))
    # the rejected frame is framed in red, in the picture and by the page
    rej = by_src["frames/round-000/view-02.thumb.jpg"]
    assert "rejected" in rej["fig"]
    edge = _region(shot, rej["r"], 0.0, 0.3, 0.01, 0.7)
    assert np.abs(edge.mean(0) - np.array(REJECTED_RGB)).max() < 40, edge.mean(0)
    assert "unlabeled" in by_src["frames/round-001/view-01.thumb.jpg"]["fig"]

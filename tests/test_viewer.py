"""The viewer: its on-disk format (views.json, scene.ply, images), what it draws, and ``obact view`` served
and screenshotted by headless Chromium."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from obact_jax.geometry import host
from obact_jax.sim import aloha
from obact_jax.splat import Gaussians
from obact_jax.viewer import data as vd
from obact_jax.viewer.scene import camera_colour, robot_meshes, score_range, splat_arrays

BLOB = np.array([0.0, 0.45, 0.06])  # where the tiny scene's Gaussians sit (on the table, between the arms)
BLOB_RGB = (0.0, 0.85, 1.0)  # a hue no frustum or robot link has: the screenshot looks for it


def tiny_gaussians(n: int = 600, seed: int = 0) -> Gaussians:
    rng = np.random.default_rng(seed)
    pts = BLOB + rng.normal(size=(n, 3)) * np.array([0.04, 0.04, 0.03])
    return Gaussians.from_points(pts.astype(np.float32), np.array(BLOB_RGB, np.float32), scales=0.012, opacity=0.95)


def tiny_run(folder, *, gaussians: bool = True) -> vd.ViewerData:
    """A stored run: Gaussians on the table, two exploration views with images, three candidates (one
    infeasible), a refined view with a render, the robot at home."""
    k = vd.Intrinsics.of(aloha.wrist_camera(64, 48))
    look = lambda eye: host.look_at_np(np.asarray(eye), BLOB)  # noqa: E731
    img = np.zeros((48, 64, 3), np.uint8)
    img[:, :32] = (255, 0, 0)
    cams = [vd.ViewerCamera("explore_0", "exploration", look([-0.3, 0.3, 0.3]), k, arm="left",
                            image="images/explore_0.png", note="exploration 0"),
            vd.ViewerCamera("explore_3", "exploration", look([0.3, 0.3, 0.3]), k, arm="right",
                            image="images/explore_3.png", note="exploration 3")]
    for i, (eye, s, f) in enumerate([([-0.2, 0.2, 0.3], 0.1, True), ([0.0, 0.15, 0.35], 0.9, True),
                                     ([0.2, 0.2, 0.3], None, False)]):
        cams.append(vd.ViewerCamera(f"candidate_{i}", "candidate", look(eye), k, arm="left", score=s, feasible=f))
    cams.append(vd.ViewerCamera("refined", "refined", look([0.0, 0.2, 0.3]), k, arm="left",
                                render="images/render_refined.png"))
    q = aloha.build_scene().home_qpos()
    from obact_jax.viewer.plan import robot_pose
    data = vd.ViewerData(title="tiny run", cameras=tuple(cams), scene=vd.SCENE_FILE if gaussians else "",
                         robot=robot_pose(aloha.build_scene(), q), look_at=BLOB,
                         info={"observer": "left", "valid": True})
    vd.write_viewer_data(folder, data, tiny_gaussians() if gaussians else None,
                         {"explore_0": img, "explore_3": img[::-1], "render_refined": img[:, ::-1] / 255.0})
    return data


def test_viewer_data_round_trip(tmp_path):
    data = tiny_run(tmp_path / "run")
    back, g = vd.load_viewer_data(tmp_path / "run")
    assert back.to_json() == data.to_json()
    assert g.num_gaussians == 600
    np.testing.assert_allclose(np.asarray(g.means), np.asarray(tiny_gaussians().means), atol=0)
    raw = json.loads((tmp_path / "run" / vd.DATA_FILE).read_text())
    assert raw["format"] == vd.FORMAT and len(raw["cameras"][0]["T_world_cam"]) == 4
    assert [c.name for c in back.of_role("candidate")] == ["candidate_0", "candidate_1", "candidate_2"]
    assert back.robot.joints["left"].shape == (6,)


def test_viewer_data_refuses_bad_input(tmp_path):
    k = vd.Intrinsics(50.0, 50.0, 32.0, 24.0, 64, 48)
    with pytest.raises(ValueError, match="role"):
        vd.ViewerCamera("a", "nonsense", np.eye(4), k)
    with pytest.raises(ValueError, match="T_world_cam"):
        vd.ViewerCamera("a", "exploration", np.eye(3), k)
    with pytest.raises(ValueError, match="score"):
        vd.ViewerCamera("a", "candidate", np.eye(4), k, score=float("nan"))
    with pytest.raises(ValueError, match="unique"):
        vd.ViewerData("t", (vd.ViewerCamera("a", "refined", np.eye(4), k),) * 2)
    with pytest.raises(ValueError, match="not given"):
        vd.write_viewer_data(tmp_path, vd.ViewerData("t", (vd.ViewerCamera("a", "reached", np.eye(4), k,
                                                                            image="images/a.png"),)))
    with pytest.raises(FileNotFoundError, match="views.json"):
        vd.load_viewer_data(tmp_path / "nothing")
    tiny_run(tmp_path / "run")
    os.remove(tmp_path / "run" / "images" / "explore_0.png")
    with pytest.raises(ValueError, match="missing"):
        vd.load_viewer_data(tmp_path / "run")


def test_find_viewer_folders(tmp_path):
    tiny_run(tmp_path / "viewer" / "tt_av_pick_mug_occ" / "0001", gaussians=False)
    tiny_run(tmp_path / "viewer" / "tt_av_pick_mug_occ" / "0000", gaussians=False)
    found = vd.find_viewer_folders(tmp_path)
    assert [os.path.relpath(f, tmp_path) for f in found] == ["viewer/tt_av_pick_mug_occ/0000",
                                                             "viewer/tt_av_pick_mug_occ/0001"]
    assert vd.find_viewer_folders(tmp_path / "viewer" / "tt_av_pick_mug_occ" / "0000") == [found[0]]
    with pytest.raises(FileNotFoundError):
        vd.find_viewer_folders(tmp_path / "absent")


def test_what_is_drawn(tmp_path):
    data = tiny_run(tmp_path / "run")
    s = splat_arrays(tiny_gaussians())
    assert s.covariances.shape == (600, 3, 3) and s.opacity.shape == (600, 1)
    np.testing.assert_allclose(s.covariances[0], np.eye(3) * 0.012 ** 2, rtol=1e-4)
    np.testing.assert_allclose(s.rgb[0], BLOB_RGB, atol=1e-5)
    lo, hi = score_range(data.cameras)
    assert (lo, hi) == (0.1, 0.9)
    cand = {c.name: camera_colour(c, (lo, hi), "left") for c in data.of_role("candidate")}
    assert sum(cand["candidate_1"]) > sum(cand["candidate_0"])  # brighter for the better score
    assert cand["candidate_2"] == (150, 150, 150)  # infeasible: grey
    ex = [camera_colour(c, (lo, hi), "left") for c in data.of_role("exploration")]
    assert ex[0] != ex[1]  # observer's and actor's views differ
    links = robot_meshes(data.robot)
    assert len(links) == 2 * 10  # per arm: base, 6 link capsules, palm, camera body... and two pads
    left = [m for m in links if m.name.startswith("left_")]
    base = next(m for m in left if m.name == "left_base")
    np.testing.assert_allclose(base.vertices.mean(0)[:2], aloha.BASE_POS["left"][:2], atol=1e-6)


# ------------------------------------------------------------------------------------------ the browser
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, proc, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"obact view exited early: {proc.communicate()[1].decode()[-2000:]}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"obact view did not listen on port {port} within {timeout} s")


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    # CI installs it (.ci/run); a machine without it cannot check the page
    pytest.fail("headless Chromium is needed for the viewer screenshot (apt-get install chromium; .ci/run does)")


class Browser:
    """Headless Chromium (software WebGL) on a loopback DevTools port: ``shot()`` takes a screenshot of the
    page as it is now (real time passes between shots, so the splat sorter's web worker gets to run, which
    Chromium's --virtual-time-budget screenshots do not wait for)."""

    def __init__(self, url: str, profile: str, size=(1000, 700)):
        import json as _json
        import urllib.request

        port = _free_port()
        self.proc = subprocess.Popen(
            [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--hide-scrollbars", "--no-first-run", "--disable-extensions",
             f"--window-size={size[0]},{size[1]}", "--remote-debugging-address=127.0.0.1",
             f"--remote-debugging-port={port}", f"--user-data-dir={profile}", url],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        end, tabs = time.monotonic() + 90, None
        while tabs is None:
            try:
                tabs = _json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=2))
            except OSError:
                if time.monotonic() > end or self.proc.poll() is not None:
                    self.close()
                    raise TimeoutError("headless Chromium did not open its DevTools port within 90 s")
                time.sleep(0.2)
        self.ws_url = next(t for t in tabs if t["type"] == "page")["webSocketDebuggerUrl"]

    def shot(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the page now."""
        import base64
        import json as _json

        import cv2
        from websockets.sync.client import connect

        with connect(self.ws_url, max_size=None, open_timeout=10) as ws:
            ws.send(_json.dumps({"id": 1, "method": "Page.captureScreenshot", "params": {"format": "png"}}))
            while True:
                msg = _json.loads(ws.recv(timeout=30))
                if msg.get("id") == 1:
                    break
        png = np.frombuffer(base64.b64decode(msg["result"]["data"]), np.uint8)
        return cv2.imdecode(png, cv2.IMREAD_COLOR)[..., ::-1]

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


def blob_pixels(img: np.ndarray) -> int:
    """Pixels of the 3D canvas (left of the control panel) in the tiny scene's Gaussian colour."""
    canvas = img[:, : int(0.6 * img.shape[1])].astype(int)
    return int((np.abs(canvas - np.array(BLOB_RGB) * 255).max(-1) < 60).sum())


def test_obact_view_draws_the_scene(tmp_path):
    """``obact view`` serves the page; Chromium draws the Gaussians, the robot and the frustums on a canvas
    (polled for at most 120 s: software WebGL and the splat sorter take a few seconds, more on a loaded
    machine; each wait is bounded)."""
    tiny_run(tmp_path / "run")
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "obact_jax.cli", "view", str(tmp_path), "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ, OBACT_JAX_CACHE="off"))
    browser = None
    try:
        _wait_port(port, proc, timeout=180)  # the server imports JAX, MuJoCo and viser first
        browser = Browser(f"http://127.0.0.1:{port}", str(tmp_path / "profile"))
        end = time.monotonic() + 120
        img = browser.shot()
        while blob_pixels(img) < 300 and time.monotonic() < end:
            time.sleep(1.0)
            img = browser.shot()
        assert proc.poll() is None, f"obact view stopped: {proc.communicate()[1].decode()[-2000:]}"
    finally:
        if browser is not None:
            browser.close()
        proc.terminate()
        proc.wait(timeout=20)
    import cv2
    cv2.imwrite(str(tmp_path / "shot.png"), img[..., ::-1])
    assert blob_pixels(img) >= 300, f"the Gaussians' colour covers {blob_pixels(img)} pixels (see {tmp_path}/shot.png)"
    canvas = img[:, : int(0.6 * img.shape[1])].astype(int)
    dark = int((canvas.max(-1) < 140).sum())  # the robot's links and the frustums' lines
    assert dark > 2000, f"only {dark} dark pixels on the canvas: no robot drawn"
    # the frustum images of the exploration views: their red halves
    red = int(((canvas[..., 0] > 200) & (canvas[..., 1] < 90) & (canvas[..., 2] < 90)).sum())
    assert red > 100, f"only {red} red pixels: the exploration images are not on their frustums"


def test_click_shows_image_and_render(tmp_path):
    """What a click on a frustum does (``RunViewer.select``), and the 3DGS render of a camera."""
    from obact_jax.viewer.server import RunViewer

    tiny_run(tmp_path / "run")
    v = RunViewer(tmp_path, port=_free_port())
    try:
        v.select("explore_0")
        assert "exploration 0" in v._selected.content
        assert v._image.image.shape[1] >= 64
        v.select("refined")  # a stored render
        assert v._render.image.shape[:2] == (48, 64)
        img = v.render("candidate_1")  # looks at the Gaussians: their colour fills the middle
        assert img.shape == (48, 64, 3)
        assert blob_pixels(np.pad(img, ((0, 0), (0, 64), (0, 0)))) > 100
        v.select("candidate_1")  # no stored render: rendered on a thread, which close() waits for
        with pytest.raises(ValueError, match="no camera"):
            v.select("nonsense")
    finally:
        v.close()
    shown = np.asarray(v._render.image)  # as the panel holds it (JPEG-coded for the browser)
    assert shown.shape == img.shape and np.abs(shown.astype(int) - img.astype(int)).mean() < 5


@pytest.mark.slow
def test_demo_leaves_viewer_data_a_video_and_says_where(tmp_path, capsys):
    """``obact demo --video`` (fast preset): the viewer folder loads with every stage's cameras, the video
    films the observer's moves, and the last lines say where everything is and how to open it."""
    import io

    from obact_jax.active.pipeline import PipelineConfig
    from obact_jax.demo import run_demo
    from obact_jax.sim.video import read_mp4

    out = tmp_path / "demo"
    summary = run_demo(str(out), config=PipelineConfig.fast(), video=True, stream=io.StringIO())
    data, g = vd.load_viewer_data(out / "viewer")
    roles = {c.role for c in data.cameras}
    assert {"exploration", "candidate", "reached", "demo_truth"} <= roles and g.num_gaussians > 0
    assert summary["viewer"] == "viewer/views.json" and summary["video"] == "videos/demo.mp4"
    frames, fps = read_mp4(out / summary["video"])
    assert frames.shape[1:] == (240, 320, 3) and len(frames) > 30 and fps == pytest.approx(10.0)
    said = capsys.readouterr().out
    assert f"obact view {out}" in said and "http://127.0.0.1:8080" in said and "demo.mp4" in said

"""The studio in a real browser: Debian chromium (WebGL on SwiftShader) driven by playwright
against a live server on a free port.

Loads a session, adds keypoints by clicking canvas positions computed from the browser
camera the server set, runs FPS, opens a heatmap, runs matching and exports a template;
asserts on the server state and the exported file. Screenshots go to test-artifacts/.
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest

from kdil_studio.studio.app import serve
from kdil_studio.studio.scene import pick
from kdil_studio.template.model import KnowledgeTemplate
from test_studio_state import extractor, make_session, studio_data  # noqa: F401  (shared fixtures)

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
EYE = np.array([1.05, -0.55, 0.60])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout: float = 30.0, what: str = "condition"):
    end = time.time() + timeout
    while time.time() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def to_canvas(camera, points: np.ndarray) -> np.ndarray:
    """(N, 2) CSS pixels of base-frame points in a viser client's view (OpenCV pinhole, vertical fov)."""
    import viser.transforms as vtf

    rot = vtf.SO3(np.asarray(camera.wxyz)).as_matrix()
    pc = (np.asarray(points, np.float64) - np.asarray(camera.position)) @ rot
    h, w = camera.image_height, camera.image_width
    f = (h / 2) / np.tan(camera.fov / 2)
    return np.stack([f * pc[:, 0] / pc[:, 2] + w / 2, f * pc[:, 1] / pc[:, 2] + h / 2], axis=1)


def test_studio_in_a_real_browser(tmp_path, studio_data, extractor):  # noqa: F811
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(exist_ok=True)
    make_session(tmp_path, "demo", studio_data)
    app = serve("demo", port=free_port(), root=tmp_path, block=False, extractor=extractor)
    st = app.studio
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(app.url)
            page.wait_for_selector("canvas", timeout=60_000)
            client = wait_for(lambda: next(iter(app.server.get_clients().values()), None), what="a client")
            wait_for(lambda: client.camera.image_width > 0, what="the browser camera")
            # A known view: the server sets the browser camera, the browser reports it back.
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = tuple(EYE)
            client.camera.look_at = (0.52, 0.0, 0.05)
            client.camera.fov = np.radians(50.0)
            wait_for(lambda: np.allclose(client.camera.position, EYE, atol=1e-3)
                     and abs(client.camera.fov - np.radians(50.0)) < 1e-3, what="camera pose round trip")
            time.sleep(1.5)  # let SwiftShader draw the cloud
            page.screenshot(path=str(ARTIFACTS / "studio-scene.png"))

            # --- click three visible mug points: each becomes a keypoint at (or next to) it.
            scene = st.scene()
            pts = scene.cloud.points
            candidates = [i for i in np.flatnonzero(scene.object_mask("mug"))[::5]
                          if pick(pts, EYE, pts[i] - EYE) == i]
            chosen = [candidates[j] for j in np.linspace(0, len(candidates) - 1, 3).astype(int)]
            pixels = to_canvas(client.camera, pts[chosen])
            box = page.locator("canvas").first.bounding_box()
            for n, (i, (u, v)) in enumerate(zip(chosen, pixels)):
                page.mouse.click(box["x"] + u, box["y"] + v)
                wait_for(lambda: len(st.draft("mug")["keypoints"]) == n + 1, what=f"keypoint {n} from a click")
                got = np.asarray(st.draft("mug")["keypoints"][n]["position"])
                # Within a few pixels of the aimed point: ~1 cm at this distance.
                assert np.linalg.norm(got - pts[i]) < 0.015, (n, got, pts[i])
            assert app.timings_ms["click"] < 1000
            time.sleep(0.5)
            page.screenshot(path=str(ARTIFACTS / "studio-clicked.png"))

            # --- FPS with K = 7 from the Annotate tab.
            page.get_by_role("tab", name="Annotate").click()
            app._handles["fps_k"].value = 7
            page.get_by_role("button", name="Sample").click()
            wait_for(lambda: len(st.draft("mug")["keypoints"]) == 7, what="FPS keypoints")
            mask = st.object_mask()
            assert mask[[kp["point"] for kp in st.draft("mug")["keypoints"]]].all()
            time.sleep(1.0)
            page.screenshot(path=str(ARTIFACTS / "studio-fps.png"))

            # --- heatmap of keypoint 0, then matching on this frame.
            page.get_by_role("tab", name="Inspect").click()
            page.get_by_role("button", name="Heatmap of selected keypoint").click()
            wait_for(lambda: st.data["view"]["color_mode"] == "similarity", what="heatmap")
            time.sleep(1.0)
            page.screenshot(path=str(ARTIFACTS / "studio-heatmap.png"))
            page.get_by_role("button", name="Match this frame").click()
            result = wait_for(lambda: st.last_match, what="a match result")
            assert result.ok and int(result.inliers.sum()) == 7
            assert np.abs(result.positions - st.template().positions).max() < 1e-6
            wait_for(lambda: "inliers" in app._handles["match_info"].content, what="match table")
            time.sleep(1.0)
            page.screenshot(path=str(ARTIFACTS / "studio-match.png"))

            # --- export from the Annotate tab; the file validates and matches back.
            page.get_by_role("tab", name="Annotate").click()
            page.get_by_role("button", name="Export template").click()
            out = st.folder / "templates" / "mug.json"
            wait_for(out.exists, what="the exported template")
            template = KnowledgeTemplate.load(out)
            assert len(template.keypoints) == 7 and template.category == "mug"
            from kdil_studio.matching.pipeline import match

            again = match(template, st.scene().cloud, backend=extractor.backend())
            assert again.ok and np.abs(again.positions - template.positions).max() < 1e-6
            page.screenshot(path=str(ARTIFACTS / "studio-export.png"))
            browser.close()
    finally:
        app.stop()
    # Everything was autosaved: the session file holds the 7 keypoints and the heatmap view.
    from kdil_studio.studio.session import load_session

    saved = load_session(tmp_path / "demo" / "session.json")
    assert len(saved["templates"]["mug"]["keypoints"]) == 7 and saved["view"]["color_mode"] == "similarity"

"""The studio in a real browser: Debian chromium (WebGL on SwiftShader) driven by playwright
against a live server on a free port.

Loads a session, adds keypoints by clicking canvas positions computed from the browser
camera the server set, runs FPS, opens a heatmap, runs matching and exports a template;
asserts on the server state and the exported file. A second test trains a policy from the
Train tab (progress bar and loss plot in the browser, across a reload and a server restart),
then runs a recorded rollout from the Rollout tab and opens its replay in Rerun's web viewer.
Screenshots go to test-artifacts/.
"""

from __future__ import annotations

import json
import socket
import time
import urllib.parse
import urllib.request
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


def open_studio(p, url: str, height: int):
    """Chromium (the module's flags) with one 1280 x ``height`` page on the studio, its canvas up."""
    browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
    page = browser.new_page(viewport={"width": 1280, "height": height})
    page.set_default_timeout(90_000)  # WebGL on SwiftShader is slow on a busy 2-core machine
    page.goto(url)
    page.wait_for_selector("canvas", timeout=60_000)
    return browser, page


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
            browser, page = open_studio(p, app.url, 800)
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
            assert (st.folder / "templates" / "mug.json").is_file()  # written from the draft by every edit
            page.get_by_role("button", name="Export a copy").click()
            out = st.folder / "templates" / "exports" / "mug.json"
            wait_for(out.exists, what="the exported template")
            assert out.read_bytes() == (st.folder / "templates" / "mug.json").read_bytes()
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
    from kdil_studio.session.format import load_session

    saved = load_session(tmp_path / "demo" / "session.json")
    assert len(saved["templates"]["mug"]["keypoints"]) == 7 and saved["view"]["color_mode"] == "similarity"



def _chart_points(page) -> list[int]:
    """Points of every uPlot chart the page draws (viser's E2E testpoint), x range finite."""
    return page.evaluate("""() => Object.values(window.__viserTestpoints?.uplots ?? {}).map(u =>
        Number.isFinite(u.chart.scales.x.min) && Number.isFinite(u.chart.scales.x.max) ? u.chart.data[0].length : -1)""")


def test_training_from_the_train_tab(tmp_path, studio_data, extractor, monkeypatch):  # noqa: F811
    """Annotate the templates, start training in the Train tab: the run names the session
    templates' hashes, the loss plot draws while it trains (before any reload); after a browser
    reload and a server restart the tab shows the same job and its progress bar advances."""
    from playwright.sync_api import sync_playwright

    from kdil_studio.session.templates import file_hash

    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # the job's torch: one thread on the shared machine
    ARTIFACTS.mkdir(exist_ok=True)
    make_session(tmp_path, "demo", studio_data, preset="mug")
    app = serve("demo", port=free_port(), root=tmp_path, block=False, extractor=extractor)
    st = app.studio
    try:
        with sync_playwright() as p:
            browser, page = open_studio(p, app.url, 900)
            page.get_by_role("tab", name="Train").click()
            page.get_by_text("Cannot train yet").first.wait_for(timeout=30_000)  # no templates yet: it says so
            page.get_by_role("tab", name="Annotate").click()
            app._handles["fps_k"].value = 6
            page.get_by_role("button", name="Sample").click()  # the mug's template, in the browser
            wait_for(lambda: len(st.draft("mug")["keypoints"]) == 6, what="FPS keypoints")
            st.set_object("coaster")
            st.sample(k=4)
            hashes = {r: file_hash(st.folder / "templates" / f"{r}.json") for r in ("coaster", "mug")}
            page.get_by_role("tab", name="Train").click()
            page.get_by_text(hashes["mug"][7:19]).first.wait_for(timeout=30_000)  # the tab names what trains
            app.jobs.train.obs.value, app.jobs.train.steps.value = "fine", 600
            app.jobs.train.tiny.value = True  # `kdil-studio train --tiny`: seconds, not minutes
            page.get_by_role("button", name="Start training").click()
            job = wait_for(app.jobs.train.shown, what="the job the click started")
            assert (job.run, job.params["steps"], job.params["obs"]) == ("mug_fine_s0", 600, "fine")
            run_json = st.folder / "runs" / "mug_fine_s0" / "run.json"
            wait_for(run_json.exists, timeout=120, what="the run's run.json")
            assert json.loads(run_json.read_text())["templates"] == hashes  # what was annotated is what trains
            wait_for(lambda: max(_chart_points(page), default=0) > 1, timeout=150,
                     what="loss points in the browser's plot before any reload")
            label = f"{job.id} ({job.run})"
            page.reload()  # the GUI is the server's: a reloaded page shows the same job
            page.get_by_role("tab", name="Train").click()
            page.locator(f'input[value="{label}"]').first.wait_for(state="attached", timeout=30_000)

            app.stop()  # a server restart: the job runs on, the new server's tab finds it
            app = serve("demo", port=free_port(), root=tmp_path, block=False, extractor=extractor)
            assert app.jobs.train.shown().id == job.id
            page.goto(app.url)
            page.get_by_role("tab", name="Train").click()
            page.locator(f'input[value="{label}"]').first.wait_for(state="attached", timeout=30_000)
            bar = page.get_by_role("progressbar").first
            seen = set()
            end = time.time() + 150
            while app.jobs.manager.job(job.id).status == "running" and time.time() < end:
                seen.add(float(bar.get_attribute("aria-valuenow")))
                time.sleep(0.1)
            assert app.jobs.manager.job(job.id).status == "finished", app.jobs.manager.log_tail(job)
            wait_for(lambda: float(bar.get_attribute("aria-valuenow")) == 100.0, what="a full progress bar")
            between = sorted(v for v in seen if 0 < v < 100)
            assert len(between) >= 3, seen  # the browser saw the bar advance while training ran
            page.get_by_text("finished").first.wait_for(timeout=10_000)

            steps, losses = app.jobs.train.plot.data
            assert steps.tolist() == list(range(10, 601, 10)) and np.all(np.isfinite(losses))
            page.locator(".uplot .u-over").first.hover()  # the legend shows the loss under the cursor
            legend = page.locator(".uplot .u-legend .u-series").nth(1).locator(".u-value")
            shown = wait_for(lambda: legend.inner_text().strip() not in ("", "--") and legend.inner_text(),
                             what="a loss value in the plot's legend")
            assert np.isclose(float(shown), losses, rtol=1e-2).any(), (shown, losses)  # one of the logged losses
            time.sleep(0.5)
            page.screenshot(path=str(ARTIFACTS / "studio-train.png"))

            # --- one recorded rollout of the new run from the Rollout tab, then its replay. The
            # restarted server runs the unmodified `kdil-studio rollout` (the run's network is small).
            page.get_by_role("tab", name="Rollout").click()
            panel = app.jobs.rollout
            wait_for(lambda: panel.run.value == "mug_fine_s0", what="the trained run in the Run dropdown")
            panel.episodes.value = 1
            page.get_by_role("button", name="Start rollouts").click()
            roll = wait_for(panel.shown, what="the rollout job")
            page.get_by_text("successes").first.wait_for(timeout=150_000)  # the counter, once episode 1 is in
            wait_for(lambda: app.jobs.manager.job(roll.id).status != "running", timeout=150, what="the rollouts")
            (row,) = app.jobs.manager.rollout_progress(app.jobs.manager.job(roll.id)).rows
            page.get_by_text(f"{int(row['success'])} / 1 successes").first.wait_for(timeout=10_000)
            cells = page.locator("table").last.locator("tbody tr").first.locator("td").all_inner_texts()
            assert cells[:5] == ["0", row["instance"], str(row["seed"]), "yes" if row["success"] else "no",
                                 str(row["steps"])]
            wait_for(lambda: panel.replay_path() is not None, what="the recorded episode in Replay episode")
            assert panel.replay_path() == str(app.studio.folder.resolve() / row["rrd"])
            page.get_by_text(f"kdil-studio replay {panel.replay_path()} --web").first.wait_for(timeout=10_000)
            page.get_by_role("button", name="Open in the web viewer").click()
            link = page.get_by_role("link", name="http://127.0.0.1").first
            link.wait_for(timeout=60_000)
            viewer = urllib.parse.urlsplit(link.get_attribute("href"))
            with urllib.request.urlopen(f"http://{viewer.netloc}/", timeout=10) as answer:  # the viewer serves
                assert answer.status == 200
            time.sleep(0.5)
            page.screenshot(path=str(ARTIFACTS / "studio-rollout.png"))
            browser.close()
    finally:
        app.stop()

"""The studio in a real browser: Debian chromium (WebGL on SwiftShader) driven by playwright
against a live server on a free port.

The first test walks through "annotate your own object": opens a session, picks the object
by clicking it, adds keypoints by clicking canvas positions computed from the browser
camera the server set, runs FPS, opens a heatmap, matches on the source frame and on
another episode, compares top-1 / coarse / fine, exports a template and matches all
episodes; it asserts on the server state and the exported file. The second trains a policy
from the Train tab (progress bar and loss plot in the browser, across a reload and a server
restart), runs a recorded rollout from the Rollout tab and opens its replay in Rerun's web
viewer. The screenshots of both are the walkthrough's in ``docs/studio.md``
(``docs/images/*.png``, each under 300 kB).
"""

from __future__ import annotations

import io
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
IMAGES = Path(__file__).resolve().parent.parent / "docs" / "images"
IMAGE_LIMIT = 300_000
"""Bytes: the most a walkthrough screenshot may weigh in the repository."""
EYE = np.array([1.05, -0.55, 0.60])
HIDE_WEBGL_NOTICE = """document.addEventListener("DOMContentLoaded", () => {
  const style = document.createElement("style");
  style.textContent = "#webgl-software-rendering { display: none !important; }";
  document.head.appendChild(style);
});"""
"""viser's "software WebGL" notice (SwiftShader here) would sit on every screenshot; the studio's own notices stay."""


def shot(page, name: str) -> Path:
    """Save a screenshot of ``page`` as ``docs/images/<name>.png``, 256 colours (small enough to commit)."""
    from PIL import Image

    IMAGES.mkdir(parents=True, exist_ok=True)
    image = Image.open(io.BytesIO(page.screenshot(timeout=180_000))).convert("RGB")
    path = IMAGES / f"{name}.png"
    image.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    assert path.stat().st_size < IMAGE_LIMIT, (path, path.stat().st_size)
    return path


@pytest.fixture(scope="module")
def two_episodes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated mug dataset of two episodes: "match another episode"."""
    from kdil_studio.sim.generate import generate

    out = tmp_path_factory.mktemp("two-episodes") / "mug_seen.zarr"
    generate("mug", 2, "seen", 0, out)
    return out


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
    page.add_init_script(HIDE_WEBGL_NOTICE)
    page.goto(url)
    page.wait_for_selector("canvas", timeout=60_000)
    return browser, page


def to_canvas(camera, points: np.ndarray, size: tuple[float, float]) -> np.ndarray:
    """(N, 2) CSS pixels of base-frame points in a viser client's view (OpenCV pinhole, vertical
    fov) on a canvas of ``size`` = (width, height) CSS pixels: the canvas as it is now, not the
    image size the browser last reported, which lags a resize of the page's layout."""
    import viser.transforms as vtf

    rot = vtf.SO3(np.asarray(camera.wxyz)).as_matrix()
    pc = (np.asarray(points, np.float64) - np.asarray(camera.position)) @ rot
    w, h = size
    f = (h / 2) / np.tan(camera.fov / 2)
    return np.stack([f * pc[:, 0] / pc[:, 2] + w / 2, f * pc[:, 1] / pc[:, 2] + h / 2], axis=1)


def ui_of(app):
    """The one browser's view of the server (its panels, its Studio view)."""
    return wait_for(lambda: next(iter(app.clients()), None), what="the browser's view")


def click_points(page, client, points: np.ndarray) -> None:
    """Click the canvas where each base-frame point shows in ``client``'s view."""
    box = page.locator("canvas").first.bounding_box()
    for u, v in to_canvas(client.camera, points, (box["width"], box["height"])):
        page.mouse.click(box["x"] + u, box["y"] + v)


def test_studio_in_a_real_browser(tmp_path, studio_data, extractor, two_episodes):  # noqa: F811
    from playwright.sync_api import sync_playwright

    make_session(tmp_path, "demo", {**studio_data, "dataset": two_episodes})
    app = serve("demo", port=free_port(), root=tmp_path, block=False, extractor=extractor)
    try:
        with sync_playwright() as p:
            browser, page = open_studio(p, app.url, 800)
            client = wait_for(lambda: next(iter(app.server.get_clients().values()), None), what="a client")
            ui = ui_of(app)
            st = ui.view
            wait_for(lambda: client.camera.image_width > 0, what="the browser camera")
            ui.wait_idle()
            time.sleep(4.0)  # let SwiftShader draw (and fade in) the cloud
            shot(page, "01-open-session")  # the first view: the object framed
            # A known view: the server sets the browser camera, the browser reports it back.
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = tuple(EYE)
            client.camera.look_at = (0.52, 0.0, 0.05)
            client.camera.fov = np.radians(50.0)
            wait_for(lambda: np.allclose(client.camera.position, EYE, atol=1e-3)
                     and abs(client.camera.fov - np.radians(50.0)) < 1e-3, what="camera pose round trip")

            # --- pick the object by clicking it (Click does: select object).
            st.set_object("coaster")
            ui.wait_idle()
            scene = st.scene()
            pts = scene.cloud.points
            candidates = [i for i in np.flatnonzero(scene.object_mask("mug"))[::5]
                          if pick(pts, EYE, pts[i] - EYE) == i]
            ui.scene.click_mode.value = "select object"
            # The session's first click can come before the browser has the click listener the mode
            # switch sends it, or while SwiftShader is still drawing; selecting is idempotent, so a lost
            # click is clicked again (twice at most) rather than waited for.
            for attempt in range(3):
                click_points(page, client, pts[candidates[len(candidates) // 2]][None])
                try:
                    wait_for(lambda: st.role == "mug", timeout=20.0, what="the mug picked by a click")
                    break
                except AssertionError:
                    if attempt == 2:
                        box = page.locator("canvas").first.bounding_box()
                        raise AssertionError(
                            f"3 clicks did not pick the mug (role {st.role}); the browser camera at "
                            f"{np.round(client.camera.position, 3)} reports {client.camera.image_width}x"
                            f"{client.camera.image_height}, the canvas is {box['width']}x{box['height']}") from None
            ui.wait_idle()
            time.sleep(1.0)
            shot(page, "02-pick-object")

            # --- click three visible mug points: each becomes a keypoint at (or next to) it; a
            # click on the table adds nothing.
            ui.scene.click_mode.value = "add keypoint"
            chosen = [candidates[j] for j in np.linspace(0, len(candidates) - 1, 3).astype(int)]
            for n, i in enumerate(chosen):
                click_points(page, client, pts[i][None])
                wait_for(lambda: len(st.draft("mug")["keypoints"]) == n + 1, what=f"keypoint {n} from a click")
                got = np.asarray(st.draft("mug")["keypoints"][n]["position"])
                # Within a few pixels of the aimed point: ~1 cm at this distance.
                assert np.linalg.norm(got - pts[i]) < 0.015, (n, got, pts[i])
            assert ui.timings_ms["click"] < 1000
            table = [i for i in np.flatnonzero(scene.labels < 0)[::50] if pick(pts, EYE, pts[i] - EYE) == i]
            click_points(page, client, pts[table[len(table) // 2]][None])
            ui.wait_idle()
            assert len(st.draft("mug")["keypoints"]) == 3  # the table is not the mug
            time.sleep(0.5)

            # --- FPS with K = 7 from the Annotate tab.
            page.get_by_role("tab", name="Annotate").click()
            ui.annotate.fps_k.value = 7
            page.get_by_role("button", name="Sample").click()
            wait_for(lambda: len(st.draft("mug")["keypoints"]) == 7, what="FPS keypoints")
            mask = st.object_mask()
            assert mask[[kp["point"] for kp in st.draft("mug")["keypoints"]]].all()
            # Rename keypoint 2 by typing its name and pressing Enter.
            ui.select(2)
            ui.wait_idle()
            field = page.locator('xpath=//label[normalize-space()="Keypoint name"]/ancestor::div[.//input][1]//input')
            # the typed text reaches the server as its own update; on a loaded machine it can come
            # after an Enter pressed at once, and Enter renames to what the server has. A fill that
            # lands while the panel still redraws the selection is lost: fill again (twice at most).
            for attempt in range(3):
                field.fill("rim")
                try:
                    wait_for(lambda: ui._typed == "rim", timeout=15.0, what="the typed name reaching the server")
                    break
                except AssertionError:
                    if attempt == 2:
                        raise
            field.press("Enter")
            wait_for(lambda: st.draft("mug")["keypoints"][2]["name"] == "rim", what="Enter renames")
            ui.wait_idle()
            time.sleep(1.0)
            shot(page, "03-fps-and-clicks")

            # --- heatmap of keypoint 2 (the Inspect tab's chooser), then matching on this frame.
            page.get_by_role("tab", name="Inspect").click()
            page.get_by_role("button", name="Heatmap of selected keypoint").click()
            wait_for(lambda: st.color_mode == "similarity", what="heatmap")
            ui.wait_idle()
            assert "keypoint <b>2: rim</b>" in ui.inspect.scale.content
            time.sleep(1.0)
            shot(page, "04-heatmap")
            page.get_by_role("button", name="Match this frame").click()
            result = wait_for(lambda: st.last_match, what="a match result")
            assert result.ok and int(result.inliers.sum()) == 7
            assert np.abs(result.positions - st.template().positions).max() < 1e-3  # its surface aligned
            ui.wait_idle()
            assert "error mm t1 / c / f" in ui.inspect.match_info.content  # the simulator knows the truth
            assert "fine aligned the template's surface" in ui.inspect.match_info.content

            # --- another episode (another mug): match there, compare top-1 / coarse / fine.
            st.set_view(color_mode="rgb")
            ui.set_frame(episode=1)
            assert st.key.episode == 1
            page.get_by_role("button", name="Match this frame").click()
            wait_for(lambda: st.last_match_key == st.key, what="a match on episode 1")
            page.get_by_role("tab", name="Scene").click()
            page.get_by_role("button", name="Frame the object").click()  # closer, for the screenshots
            page.get_by_role("tab", name="Inspect").click()
            ui.wait_idle()
            info = ui.inspect.match_info.content
            assert "RANSAC inliers" in info and info.count("| kp") + info.count("| rim") >= 7
            assert ("outlier" in info) == (not st.last_match.inliers.all())  # outliers are called so
            time.sleep(1.5)
            shot(page, "05-match-another-episode")
            ui.inspect.show["coarse"].value = False
            ui.inspect.links.value = True
            ui.draw_match()
            time.sleep(1.0)
            shot(page, "06-compare-top1-coarse-fine")
            ui.inspect.show["coarse"].value = True
            ui.inspect.links.value = False

            # --- export from the Annotate tab; the file validates and matches back.
            ui.set_frame(episode=0, frame=0)
            ui.wait_idle()
            ui.frame_object()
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
            # its own frame back within a millimetre: the surface's ICP does not refit the coarse scale
            assert again.ok and np.abs(again.positions - template.positions).max() < 1e-3
            page.get_by_text("templates/exports/mug.json").first.wait_for(timeout=30_000)
            time.sleep(0.5)
            shot(page, "07-export")

            # --- Align surface off (a template for other instances) and on again, on its own frame.
            # (the draft is saved a moment before the template file is rewritten: wait for both)
            box, file = page.get_by_role("checkbox", name="Align surface"), st.folder / "templates" / "mug.json"
            box.click()
            wait_for(lambda: st.draft("mug").get("align_surface") is False and KnowledgeTemplate.load(file).surface
                     is None, what="align surface off")
            box.click()
            wait_for(lambda: "align_surface" not in st.draft("mug") and KnowledgeTemplate.load(file).surface
                     is not None, what="align surface on")
            assert np.array_equal(KnowledgeTemplate.load(file).surface, template.surface)

            # --- match all episodes: a row per episode, cached for training.
            page.get_by_role("tab", name="Inspect").click()
            page.get_by_role("button", name="Match all episodes").click()
            wait_for(lambda: "2 episodes" in ui.inspect.match_all_info.content, timeout=120, what="match all")
            time.sleep(1.0)
            shot(page, "08-match-all")

            # --- a reload: the same frame, the shown match and the camera come back.
            st.run_match()
            ui.wait_idle()
            moved = (0.9, -0.7, 0.5)
            client.camera.position = moved
            wait_for(lambda: st.data["view"]["camera"] is not None
                     and np.allclose(st.data["view"]["camera"]["position"], moved, atol=1e-3), what="camera saved")
            page.reload()
            page.wait_for_selector("canvas", timeout=60_000)
            ui2 = wait_for(lambda: next((u for u in app.clients() if u is not ui), None), what="the reloaded view")
            ui2.wait_idle()
            assert ui2.view.key == st.key and ui2.view.last_match_key == st.key
            assert "RANSAC inliers" in ui2.inspect.match_info.content
            client2 = ui2.client
            wait_for(lambda: np.allclose(client2.camera.position, moved, atol=1e-3), what="the saved camera")
            browser.close()
    finally:
        app.stop()
    # Everything was autosaved: the session file holds the 7 keypoints.
    from kdil_studio.session.format import load_session

    saved = load_session(tmp_path / "demo" / "session.json")
    assert len(saved["templates"]["mug"]["keypoints"]) == 7 and saved["templates"]["mug"]["keypoints"][2]["name"] == "rim"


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
    make_session(tmp_path, "demo", studio_data, preset="mug")
    app = serve("demo", port=free_port(), root=tmp_path, block=False, extractor=extractor)
    st = app.studio
    try:
        with sync_playwright() as p:
            browser, page = open_studio(p, app.url, 900)
            page.get_by_role("tab", name="Train").click()
            page.get_by_text("Cannot train yet").first.wait_for(timeout=30_000)  # no templates yet: it says so
            page.get_by_role("tab", name="Annotate").click()
            ui = ui_of(app)
            ui.annotate.fps_k.value = 6
            page.get_by_role("button", name="Sample").click()  # the mug's template, in the browser
            wait_for(lambda: len(st.draft("mug")["keypoints"]) == 6, what="FPS keypoints")
            st.set_object("coaster")
            st.sample(k=4)
            hashes = {r: file_hash(st.folder / "templates" / f"{r}.json") for r in ("coaster", "mug")}
            page.get_by_role("tab", name="Train").click()
            page.get_by_text(hashes["mug"][7:19]).filter(visible=True).first.wait_for(timeout=30_000)  # the tab names what trains
            steps_asked = 1500  # long enough that a reload and a restart (each browser's view rebuilt) fit in
            app.jobs.train.obs.value, app.jobs.train.steps.value = "fine", steps_asked
            app.jobs.train.tiny.value = True  # `kdil-studio train --tiny`: seconds, not minutes
            page.get_by_role("button", name="Start training").click()
            job = wait_for(app.jobs.train.shown, what="the job the click started")
            assert (job.run, job.params["steps"], job.params["obs"]) == ("mug_fine_s0", steps_asked, "fine")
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
            end = time.time() + 400
            while app.jobs.manager.job(job.id).status == "running" and time.time() < end:
                seen.add(float(bar.get_attribute("aria-valuenow")))
                time.sleep(0.1)
            assert app.jobs.manager.job(job.id).status == "finished", app.jobs.manager.log_tail(job)
            wait_for(lambda: float(bar.get_attribute("aria-valuenow")) == 100.0, what="a full progress bar")
            between = sorted(v for v in seen if 0 < v < 100)
            assert len(between) >= 3, seen  # the browser saw the bar advance while training ran
            page.get_by_text("finished").first.wait_for(timeout=10_000)

            steps, losses = app.jobs.train.plot.data
            assert steps.tolist() == list(range(10, steps_asked + 1, 10)) and np.all(np.isfinite(losses))
            page.locator(".uplot .u-over").first.hover()  # the legend shows the loss under the cursor
            legend = page.locator(".uplot .u-legend .u-series").nth(1).locator(".u-value")
            shown = wait_for(lambda: legend.inner_text().strip() not in ("", "--") and legend.inner_text(),
                             what="a loss value in the plot's legend")
            assert np.isclose(float(shown), losses, rtol=1e-2).any(), (shown, losses)  # one of the logged losses
            time.sleep(0.5)
            shot(page, "09-train")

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
            shot(page, "10-roll-out")
            viewer_page = browser.new_page(viewport={"width": 1280, "height": 800})
            viewer_page.goto(link.get_attribute("href"))
            viewer_page.wait_for_selector("canvas.visible", timeout=240_000)  # the wasm viewer starts slowly here
            time.sleep(8.0)  # the wasm viewer loads the recording
            shot(viewer_page, "11-replay")
            browser.close()
    finally:
        app.stop()


def test_views_by_matching_record_each_matched_keypoint_on_another_episode(tmp_path, studio_data, extractor,  # noqa: F811
                                                                           two_episodes):
    """*Add views by matching* (no browser needed): the template of episode 0 matched on episode 1's
    first frame gives each keypoint matched there a view at that frame's point, which the template
    file averages in; a held-out episode is never used."""
    from kdil_studio.errors import InputError
    from kdil_studio.matching.pipeline import match
    from kdil_studio.session.store import SessionStore
    from kdil_studio.studio.model import Studio
    from kdil_studio.studio.scene import FrameKey

    make_session(tmp_path, "v", {**studio_data, "dataset": two_episodes})
    st = Studio(SessionStore(tmp_path / "v"), extractor=extractor)
    st.sample(k=6, seed=0)
    own = KnowledgeTemplate.load(st.templates_dir / "mug.json")
    st.store.update(lambda d: d.__setitem__("split", {"held_out_episodes": [{"dataset": "mug_seen.zarr", "episode": 1}],
                                                      "held_out_instances": []}))
    with pytest.raises(InputError, match="no other training episode"):
        st.add_views_by_matching()
    st.store.update(lambda d: d.__setitem__("split", {"held_out_episodes": [], "held_out_instances": []}))
    key = FrameKey("mug_seen.zarr", 1, 0)
    expected = match(own, st._match_cloud(st._build(key)), backend=extractor.backend())
    assert expected.ok
    assert st.add_views_by_matching() == [key]
    cloud = st._build(key).cloud
    drafted = st.draft()["keypoints"]
    got = KnowledgeTemplate.load(st.templates_dir / "mug.json")
    for kp, position, index, before, after in zip(drafted, expected.positions, expected.point_index, own.keypoints,
                                                  got.keypoints):
        if index < 0:
            assert "views" not in kp and after.views == 1
            continue
        (view,) = kp["views"]
        assert key.names(view) and np.allclose(view["position"], cloud.points[view["point"]])
        assert np.linalg.norm(cloud.points[view["point"]] - position) <= np.linalg.norm(cloud.points - position, axis=1).min() + 1e-7
        assert after.views == 2 and not np.allclose(after.feature, before.feature)
    assert sum(kp.views == 2 for kp in got.keypoints) == int((expected.point_index >= 0).sum()) > 0
    assert st.add_views_by_matching() == [key]  # again: the frame's views are replaced, not added
    assert all(len(kp.get("views", [])) <= 1 for kp in st.draft()["keypoints"])

"""The studio's viser wiring: scene nodes and GUI panels over a :class:`~kdil_studio.studio.state.Studio`.

No algorithm lives here: every button calls a :class:`Studio` method (which calls the
library); this module only draws the results. All GUI and scene nodes are created on
the server-level APIs (``server.gui``, ``server.scene``), so every browser connected to
one session sees one state; only the browser camera is per client.
"""

from __future__ import annotations

import functools
import signal
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.errors import KdilError
from kdil_studio.studio.jobs import JobManager
from kdil_studio.studio.panels.jobs import JobPanels
from kdil_studio.session.store import open_or_create
from kdil_studio.studio.model import Studio
from kdil_studio.studio.guard import check_options, guarded_server
from kdil_studio.studio.preflight import check_servable
from kdil_studio.studio.scene import FrameKey

KEYPOINT_COLOR = (255, 215, 0)
"""Gold: template keypoints (on their own frame; grey on other frames)."""
SELECTED_COLOR = (255, 0, 255)
TOP1_COLOR = (255, 140, 0)
"""Orange: top-1 (nearest feature)."""
COARSE_COLOR = (30, 144, 255)
"""Blue: coarse (RANSAC + Umeyama with scale)."""
FINE_COLOR = (50, 205, 50)
"""Green: fine (neighbourhood refinement), the paper's answer."""
CLICK_MODES = ("add keypoint", "select object", "nothing")


def _wxyz(rotation: np.ndarray) -> np.ndarray:
    import viser.transforms as vtf

    return vtf.SO3.from_matrix(np.asarray(rotation, dtype=np.float64)).wxyz


class StudioServer:
    """A running studio: the viser server, the :class:`Studio` it shows, and the panels.

    Use :func:`serve`. ``studio`` is the state (tests assert on it); ``url`` where to browse.
    """

    def __init__(self, studio: Studio, host: str = "127.0.0.1", port: int = 8080,
                 allow_origins: tuple[str, ...] = ()) -> None:
        self.studio = studio
        self.server = guarded_server(host, port, allow_origins, label=f"kdil-studio: {studio.data['name']}",
                                     verbose=False)
        self.host, self.port = host, self.server.get_port()
        self.timings_ms: dict[str, float] = {}
        """Wall time of the last click, heatmap repaint and frame switch, milliseconds."""
        self._local = threading.local()  # .syncing: this thread is setting GUI values
        self._lock = threading.RLock()
        self._handles: dict[str, Any] = {}
        self._gizmo = None
        self.server.scene.set_up_direction("+z")
        self._build_gui()
        self.server.scene.on_click()(self._guard(self._on_click))
        self.server.on_client_connect(self._on_connect)
        studio.on_change(self._on_state_change)
        try:
            self.redraw_all()
            self._restore_matches()
        except KdilError as exc:
            self.notify("could not show the session", str(exc))
        self._poll = threading.Thread(target=self._poll_file, daemon=True, name="kdil-session-poll")
        self._stopped = threading.Event()
        self._poll.start()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    # ---- helpers

    def notify(self, title: str, body: str, client: Any = None, color: str = "red") -> None:
        """A notification (not a traceback) in one browser, or in all when ``client`` is None."""
        clients = [client] if client is not None else list(self.server.get_clients().values())
        for c in clients:
            try:
                c.add_notification(title, body, auto_close_seconds=8.0, color=color)
            except Exception:  # a client that just left
                pass

    def _guard(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """Wrap a callback: KdilError -> red notification; any other error -> notification + stderr."""
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            if getattr(self._local, "syncing", False):
                return None  # a value we set ourselves, not a user's change
            event = args[0] if args else None
            client = getattr(event, "client", None)
            try:
                return fn(*args, **kwargs)
            except KdilError as exc:
                self.notify("error", str(exc), client)
            except Exception as exc:  # a bug: say so without a traceback in the page
                traceback.print_exc(file=sys.stderr)
                self.notify("internal error", f"{type(exc).__name__}: {exc} (details in the server log)", client)
            return None
        return wrapper

    def _set(self, name: str, value: Any) -> None:
        """Set a GUI value without running its callback."""
        handle = self._handles[name]
        before = getattr(self._local, "syncing", False)
        self._local.syncing = True
        try:
            handle.value = value
        finally:
            self._local.syncing = before

    # ---- GUI

    def _build_gui(self) -> None:
        gui, st, h = self.server.gui, self.studio, self._handles
        gui.configure_theme(control_width="large")
        datasets = st.datasets() or ["(none)"]
        key = st.key
        tabs = gui.add_tab_group()
        with tabs.add_tab("Scene"):
            h["dataset"] = gui.add_dropdown("Dataset", datasets, initial_value=key.dataset if key else datasets[0])
            h["episode"] = gui.add_slider("Episode", min=0, max=1, step=1, initial_value=0)
            h["frame"] = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
            h["object"] = gui.add_dropdown("Object", ["-"], initial_value="-")
            h["click_mode"] = gui.add_dropdown("Click does", CLICK_MODES, initial_value=CLICK_MODES[0])
            h["color_mode"] = gui.add_dropdown("Color by", ("rgb", "pca", "similarity"),
                                               initial_value=st.data["view"]["color_mode"])
            h["point_size"] = gui.add_slider("Point size (mm)", min=1.0, max=12.0, step=0.5,
                                             initial_value=1000 * st.data["view"]["point_size"])
            with gui.add_folder("Cameras"):
                self._camera_boxes: dict[str, Any] = {}
                names = [c.name for c in self._dataset_cameras()]
                for name in names:
                    chosen = st.data["cloud"]["cameras"]
                    box = gui.add_checkbox(name, initial_value=not chosen or name in chosen)
                    box.on_update(self._guard(self._on_cameras))
                    self._camera_boxes[name] = box
                h["show_frustums"] = gui.add_checkbox("Show frustums", initial_value=True)
                h["show_workspace"] = gui.add_checkbox("Show workspace box", initial_value=True)
            h["scene_info"] = gui.add_markdown("")
        with tabs.add_tab("Annotate"):
            h["template_name"] = gui.add_text("Template name", initial_value="")
            h["keypoint"] = gui.add_dropdown("Keypoint", ["-"], initial_value="-")
            h["kp_name"] = gui.add_text("Keypoint name", initial_value="")
            h["rename"] = gui.add_button("Rename keypoint")
            h["kp_buttons"] = gui.add_button_group("Edit", ("Up", "Down", "Delete", "Clear"))
            h["undo_redo"] = gui.add_button_group("History", ("Undo", "Redo"))
            h["gizmo"] = gui.add_checkbox("Move with gizmo (snaps to cloud)", initial_value=False)
            h["shipped"] = gui.add_button("Start from shipped template",
                                          hint="Replace this object's draft by the shipped template of its name")
            h["keypoints_table"] = gui.add_markdown("")
            with gui.add_folder("Sample (FPS in the object mask)"):
                v = st.data["view"]
                h["fps_k"] = gui.add_slider("K keypoints", min=3, max=20, step=1, initial_value=int(v["fps_k"]))
                h["w_pos"] = gui.add_slider("Position weight", min=0.0, max=2.0, step=0.05, initial_value=v["fps_weights"][0])
                h["w_color"] = gui.add_slider("Color weight", min=0.0, max=2.0, step=0.05, initial_value=v["fps_weights"][1])
                h["w_feat"] = gui.add_slider("Feature weight", min=0.0, max=2.0, step=0.05, initial_value=v["fps_weights"][2])
                h["fps_seed"] = gui.add_number("Seed", initial_value=int(v["fps_seed"]), step=1)
                h["sample"] = gui.add_button("Sample")
            with gui.add_folder("Export"):
                h["export"] = gui.add_button("Export a copy", hint="templates/exports/<template name>.json in the session")
                h["export_info"] = gui.add_markdown("")
        with tabs.add_tab("Inspect"):
            h["heatmap"] = gui.add_button("Heatmap of selected keypoint")
            h["match"] = gui.add_button("Match this frame")
            h["match_info"] = gui.add_markdown("Top-1 orange, coarse blue, fine green; lines link template → fine.")
            h["match_all"] = gui.add_button("Match all episodes")
            h["progress"] = gui.add_progress_bar(0.0, visible=False)
            h["match_all_info"] = gui.add_markdown("")
            h["jump"] = gui.add_dropdown("Jump to result", ["-"], initial_value="-")
            h["run_matches"] = gui.add_dropdown("Matches a run trained on", ["-"], initial_value="-")
        self._jumps: dict[str, tuple[dict, Any]] = {}  # jump label -> (stored row, its template)
        self.jobs = JobPanels(gui, tabs, JobManager(st.folder), self._guard, st)
        """The Train and Rollout tabs (background ``kdil-studio train`` / ``rollout`` jobs)."""
        g = self._guard
        h["dataset"].on_update(g(lambda e: self.set_frame(dataset=h["dataset"].value)))
        h["episode"].on_update(g(lambda e: self.set_frame(episode=int(h["episode"].value))))
        h["frame"].on_update(g(lambda e: self.set_frame(frame=int(h["frame"].value))))
        h["object"].on_update(g(lambda e: st.set_object(h["object"].value)))
        h["color_mode"].on_update(g(lambda e: self.set_color_mode(h["color_mode"].value)))
        h["point_size"].on_update(g(lambda e: st.set_view(point_size=h["point_size"].value / 1000.0)))
        h["show_frustums"].on_update(g(lambda e: self.draw_static()))
        h["show_workspace"].on_update(g(lambda e: self.draw_static()))
        h["keypoint"].on_update(g(lambda e: st.set_view(selected_keypoint=self._selected_from_gui())))
        h["template_name"].on_update(g(lambda e: st.rename_template(h["template_name"].value)))
        h["rename"].on_click(g(lambda e: st.rename_keypoint(self._need_selected(), h["kp_name"].value)))
        h["kp_buttons"].on_click(g(self._on_kp_button))
        h["undo_redo"].on_click(g(lambda e: st.undo() if h["undo_redo"].value == "Undo" else st.redo()))
        h["gizmo"].on_update(g(lambda e: self.draw_keypoints()))
        h["shipped"].on_click(g(lambda e: st.start_from_template()))
        h["sample"].on_click(g(self._on_sample))
        h["export"].on_click(g(self._on_export))
        h["heatmap"].on_click(g(lambda e: self.show_heatmap()))
        h["match"].on_click(g(lambda e: self.studio.run_match()))
        h["match_all"].on_click(g(self._on_match_all))
        h["jump"].on_update(g(self._on_jump))
        h["run_matches"].on_update(g(self._on_run_matches))

    def _dataset_cameras(self) -> list[Any]:
        key = self.studio.key
        if key is None:
            return []
        try:
            return self.studio.dataset(key.dataset).cameras
        except KdilError:
            return []

    def _selected_from_gui(self) -> int | None:
        value = self._handles["keypoint"].value
        return None if value == "-" else int(value.split(":")[0])

    def _need_selected(self) -> int:
        i = self.studio.data["view"].get("selected_keypoint")
        if i is None:
            raise KdilError("select a keypoint in the Keypoint dropdown first")
        return int(i)

    # ---- callbacks

    def _on_connect(self, client: Any) -> None:
        """Point a new browser's camera at the workspace from the front-right, above the table."""
        ws = self.studio.data["cloud"]["workspace"]
        centre = (np.asarray(ws["lower"]) + np.asarray(ws["upper"])) / 2
        centre[2] = 0.05
        saved = self.studio.data["view"].get("camera")
        client.camera.up_direction = (0.0, 0.0, 1.0)
        if saved:
            client.camera.position = tuple(saved["position"])
            client.camera.look_at = tuple(saved["look_at"])
        else:
            client.camera.position = (centre[0] + 0.75, centre[1] - 0.45, 0.55)
            client.camera.look_at = tuple(centre)

    def _on_click(self, event: Any) -> None:
        t0 = time.perf_counter()
        mode = self._handles["click_mode"].value
        if mode == "add keypoint":
            i = self.studio.add_keypoint_at(event.ray_origin, event.ray_direction)
            if i is None:
                self.notify("no point there", "the click ray passed no cloud point; click on the cloud",
                            event.client, color="yellow")
                return
            self.studio.set_view(selected_keypoint=i)
        elif mode == "select object":
            role = self.studio.select_object_at(event.ray_origin, event.ray_direction)
            if role is None:
                self.notify("no object there", "that point belongs to no object (table or background)",
                            event.client, color="yellow")
        self.timings_ms["click"] = 1000 * (time.perf_counter() - t0)

    def _on_cameras(self, event: Any) -> None:
        self.studio.set_cameras([n for n, box in self._camera_boxes.items() if box.value])

    def _on_kp_button(self, event: Any) -> None:
        st, action = self.studio, self._handles["kp_buttons"].value
        if action == "Clear":
            st.clear_template()
            return
        i = self._need_selected()
        if action == "Delete":
            st.delete_keypoint(i)
            n = len(st.draft()["keypoints"])
            st.set_view(selected_keypoint=min(i, n - 1) if n else None)
        else:
            j = i - 1 if action == "Up" else i + 1
            st.reorder_keypoint(i, j)
            st.set_view(selected_keypoint=j)

    def _on_sample(self, event: Any) -> None:
        h = self._handles
        self.studio.sample(k=int(h["fps_k"].value),
                           weights=(h["w_pos"].value, h["w_color"].value, h["w_feat"].value),
                           seed=int(h["fps_seed"].value))
        self.studio.set_view(selected_keypoint=0)

    def _on_export(self, event: Any) -> None:
        path = self.studio.export()
        rel = path.relative_to(self.studio.folder) if path.is_relative_to(self.studio.folder) else path
        self._handles["export_info"].content = f"wrote `{rel}` (validated)"
        self.notify("exported", f"wrote {rel}", getattr(event, "client", None), color="green")

    def _on_match_all(self, event: Any) -> None:
        bar = self._handles["progress"]
        bar.visible, bar.value = True, 0.0

        def progress(done: int, total: int) -> None:
            bar.value = 100.0 * done / max(total, 1)
        try:
            out = self.studio.match_all(progress=progress)
        finally:
            bar.visible = False
        self.draw_match_all(out)

    def _on_jump(self, event: Any) -> None:
        chosen = self._jumps.get(self._handles["jump"].value)
        if chosen is not None:
            row, template = chosen
            self.studio.show_stored(row, template)

    def _on_run_matches(self, event: Any) -> None:
        run = self._handles["run_matches"].value
        if run == "-":
            return
        data = self.studio.run_matches(run)
        role = self.studio.role if self.studio.role in data["roles"] else data["roles"][-1]
        rows = [{"dataset": r["dataset"], "episode": r["episode"], "frame": r["frame"], "result": r["results"][role],
                 "failure": None} for r in data["rows"]]
        self._set_jumps(rows, data["templates"][role], f"run {run} ({data['source']}, {role})")

    def _on_gizmo_drag_end(self, handle: Any, index: int) -> None:
        self.studio.move_keypoint(index, np.asarray(handle.position, dtype=np.float32))

    # ---- actions with timing (the benchmark calls these)

    def set_frame(self, dataset: str | None = None, episode: int | None = None, frame: int | None = None) -> None:
        t0 = time.perf_counter()
        self.studio.set_frame(dataset=dataset, episode=episode, frame=frame)
        self.timings_ms["frame_switch"] = 1000 * (time.perf_counter() - t0)
        self.studio.prefetch(self.studio.neighbours())

    def set_color_mode(self, mode: str) -> None:
        self.studio.set_view(color_mode=mode)

    def show_heatmap(self, keypoint: int | None = None) -> None:
        if keypoint is not None:
            self.studio.set_view(selected_keypoint=keypoint)
        if self.studio.data["view"]["color_mode"] != "similarity":
            self.studio.set_view(color_mode="similarity")  # redraws the cloud
        else:
            self.draw_cloud()

    def click(self, origin: tuple[float, float, float], direction: tuple[float, float, float]) -> None:
        """What a browser click does (scripted clients and the benchmark call this)."""
        event = type("Click", (), {"ray_origin": origin, "ray_direction": direction, "client": None})()
        self._on_click(event)

    # ---- drawing

    def _on_state_change(self, what: str) -> None:
        with self._lock:
            if what == "scene":
                self.redraw_all()
            elif what == "view":
                self.sync_gui()
                self.draw_cloud()
                self.draw_keypoints()
            elif what == "template":
                self.sync_gui()
                self.draw_cloud()
                self.draw_keypoints()
                self.jobs.train.describe_plan()
            elif what == "match":
                self.draw_match()

    def redraw_all(self) -> None:
        with self._lock:
            self.sync_gui()
            self.draw_static()
            self.draw_cloud()
            self.draw_keypoints()
            self.draw_match()

    def sync_gui(self) -> None:
        """Make every GUI value show the session state (after any change, by any client)."""
        self._local.syncing = True
        try:
            self._sync_gui()
        finally:
            self._local.syncing = False

    def _sync_gui(self) -> None:
        st, h = self.studio, self._handles
        key = st.key
        if key is None:
            h["scene_info"].content = f"**No dataset** in `{st.folder}`: put a `.zarr` there and restart."
            return
        ds = st.dataset(key.dataset)
        h["episode"].max = max(len(ds) - 1, 1)
        h["frame"].max = max(ds.episode(key.episode).length - 1, 1)
        self._set("dataset", key.dataset)
        self._set("episode", key.episode)
        self._set("frame", key.frame)
        scene = st.scene()
        h["object"].options = scene.roles or ["-"]
        self._set("object", st.data["current"].get("object") or "-")
        view = st.data["view"]
        self._set("color_mode", view["color_mode"])
        self._set("point_size", 1000 * view["point_size"])
        draft = st.draft()
        self._set("template_name", draft["name"])
        kps = draft["keypoints"]
        options = [f"{i}: {kp['name']}" for i, kp in enumerate(kps)] or ["-"]
        h["keypoint"].options = options
        sel = view.get("selected_keypoint")
        sel_label = options[sel] if sel is not None and 0 <= sel < len(kps) else "-"
        self._set("keypoint", sel_label)
        self._set("kp_name", kps[sel]["name"] if sel_label != "-" else "")
        rows = ["| # | name | x mm | y mm | z mm |", "|---|---|---|---|---|"]
        rows += [f"| {i} | {kp['name']} | " + " | ".join(f"{1000 * c:.1f}" for c in kp["position"]) + " |"
                 for i, kp in enumerate(kps)]
        src = draft.get("source")
        where = "" if not src else f" from {src['template']}" if "template" in src else \
            f" from `{src['dataset']}` episode {src['episode']} frame {src['frame']}"
        status = next(t for t in st.templates_status() if t["role"] == st.role)
        file = f"`templates/{st.role}.json` `{status['sha256'][:19]}…` (what training uses)" if status["sha256"] else \
            f"no `templates/{st.role}.json` yet: training needs at least 3 keypoints"
        h["keypoints_table"].content = (f"**{draft['name']}** ({st.role}): {len(kps)} keypoints{where}; {file}\n\n"
                                        + "\n".join(rows))
        mask = st.object_mask()
        t = scene.timings_ms
        h["scene_info"].content = (
            f"`{key.dataset}` episode {key.episode} frame {key.frame}: **{len(scene.cloud):,} points** "
            f"(voxel {1000 * st.data['cloud']['voxel']:.0f} mm), object `{st.role}` {int(mask.sum()):,} points "
            f"({'segmentation' if scene.from_segmentation else 'plane removal + clustering'}); "
            f"built in {sum(t.values()):.0f} ms; backend `{st.data['backend']['name']}`"
        )

    def draw_static(self) -> None:
        """Base frame, workspace box, camera frustums."""
        scene_api, st = self.server.scene, self.studio
        scene_api.add_frame("/base", axes_length=0.1, axes_radius=0.003)
        ws = st.data["cloud"]["workspace"]
        lo, hi = np.asarray(ws["lower"], np.float32), np.asarray(ws["upper"], np.float32)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        scene_api.add_line_segments("/workspace", corners[np.array(edges)], (120, 120, 120), thickness=0.002,
                                    visible=bool(self._handles["show_workspace"].value))
        enabled = set(st.data["cloud"]["cameras"]) or {c.name for c in self._dataset_cameras()}
        for cam in self._dataset_cameras():
            fov = 2 * np.arctan(cam.height / (2 * cam.fy))
            scene_api.add_camera_frustum(
                f"/cameras/{cam.name}", fov=float(fov), aspect=cam.width / cam.height, scale=0.08,
                thickness=0.002, color=(200, 60, 60) if cam.name in enabled else (150, 150, 150),
                wxyz=_wxyz(cam.T_base_cam[:3, :3]), position=cam.T_base_cam[:3, 3].astype(np.float64),
                visible=bool(self._handles["show_frustums"].value))
            scene_api.add_label(f"/cameras/{cam.name}/label", cam.name, font_screen_scale=0.8,
                                visible=bool(self._handles["show_frustums"].value))

    def cloud_colors(self) -> np.ndarray:
        """(N, 3) uint8 colors of the current cloud for the view's color mode."""
        from kdil_studio.features.similarity import colormap

        st = self.studio
        scene = st.scene()
        mode = st.data["view"]["color_mode"]
        if mode == "similarity":
            try:
                return colormap(st.heatmap())
            except KdilError as exc:
                self.notify("no heatmap", str(exc), color="yellow")
                mode = "rgb"
        colors = scene.pca_colors() if mode == "pca" else scene.cloud.colors
        role = st.data["current"].get("object")
        if role in scene.roles:  # dim everything outside the object mask, so the mask is visible
            outside = ~scene.object_mask(role)
            colors = colors.copy()
            colors[outside] = (colors[outside] * 0.55).astype(np.uint8)
        return colors

    def draw_cloud(self) -> None:
        t0 = time.perf_counter()
        st = self.studio
        scene = st.scene()
        colors = self.cloud_colors()
        size = float(st.data["view"]["point_size"])
        handle = self._handles.get("cloud_node")
        if handle is not None and getattr(self, "_cloud_key", None) == (scene.key, len(scene.cloud), size):
            handle.colors = colors  # repaint only: no geometry resent
        else:
            self._handles["cloud_node"] = self.server.scene.add_point_cloud(
                "/cloud", scene.cloud.points, colors, point_size=size, precision="float32", point_shape="circle",
                point_shading="flat")
            self._cloud_key = (scene.key, len(scene.cloud), size)
        self.timings_ms["cloud_paint"] = 1000 * (time.perf_counter() - t0)

    def draw_keypoints(self) -> None:
        st, scene_api = self.studio, self.server.scene
        draft = st.draft()
        kps = draft["keypoints"]
        sel = st.data["view"].get("selected_keypoint")
        scene_api.remove_by_name("/keypoints")
        src = draft.get("source")
        key = st.key
        here = src is None or (src["dataset"], src["episode"], src["frame"]) == (key.dataset, key.episode, key.frame)
        if not kps:
            return
        pts = np.asarray([kp["position"] for kp in kps], np.float32)
        colors = np.tile(np.array(KEYPOINT_COLOR if here else (180, 180, 180), np.uint8), (len(kps), 1))
        if sel is not None and 0 <= sel < len(kps):
            colors[sel] = SELECTED_COLOR
        scene_api.add_point_cloud("/keypoints/markers", pts, colors, point_size=0.012, precision="float32",
                                  point_shape="circle", point_shading="flat")
        for i, kp in enumerate(kps):
            scene_api.add_label(f"/keypoints/label_{i}", f"{i} {kp['name']}", position=tuple(kp["position"]),
                                font_screen_scale=0.7)
        if self._gizmo is not None:
            self._gizmo.remove()
            self._gizmo = None
        if self._handles["gizmo"].value and sel is not None and 0 <= sel < len(kps) and here:
            gizmo = scene_api.add_transform_controls("/gizmo", scale=0.08, disable_rotations=True,
                                                     position=tuple(kps[sel]["position"]))
            index = int(sel)
            gizmo.on_drag_end(self._guard(lambda e: self._on_gizmo_drag_end(gizmo, index)))
            self._gizmo = gizmo

    def draw_match(self) -> None:
        st, scene_api, h = self.studio, self.server.scene, self._handles
        result = st.last_match
        scene_api.remove_by_name("/match")
        if result is None or st.last_match_key != st.key:
            h["match_info"].content = "Press **Match this frame**: top-1 orange, coarse blue, fine green."
            return
        template = st.last_match_template
        for name, pts, color in (("top1", result.top1_positions, TOP1_COLOR),
                                 ("coarse", result.coarse_positions, COARSE_COLOR),
                                 ("fine", result.positions, FINE_COLOR)):
            if pts is not None:
                scene_api.add_point_cloud(f"/match/{name}", np.asarray(pts, np.float32), color, point_size=0.01,
                                          precision="float32", point_shape="diamond", point_shading="flat")
        links = np.stack([template.positions, result.positions], axis=1)
        scene_api.add_line_segments("/match/links", links, FINE_COLOR, thickness=0.0015)
        disp = result.displacement()
        rows = ["| # | name | status | feat. dist | coarse→fine mm | cands |", "|---|---|---|---|---|---|"]
        for i, name in enumerate(template.names):
            fd = result.feature_distance[i]
            rows.append(f"| {i} | {name} | {result.status[i].value} | {'-' if np.isnan(fd) else f'{fd:.3f}'} | "
                        f"{'-' if np.isnan(disp[i]) else f'{1000 * disp[i]:.1f}'} | {int(result.candidate_counts[i])} |")
        if result.transform is not None:
            tr = result.transform
            rot = np.asarray(tr.rotation)
            angle = np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1)))
            sim3 = (f"Sim3: scale **{tr.scale:.3f}**, rotation {angle:.1f}°, translation "
                    f"({', '.join(f'{1000 * c:.0f}' for c in np.asarray(tr.translation))}) mm")
        else:
            sim3 = "**no transform** (coarse failed: fallback to top-1)"
        t = result.timings_ms
        h["match_info"].content = (
            f"{sim3}; inliers **{int(result.inliers.sum())}/{len(template.names)}**; "
            f"total {t['total']:.0f} ms (top-1 {t['top1']:.0f}, candidates {t['candidates']:.0f}, "
            f"RANSAC {t['ransac']:.0f}, fine {t['fine']:.0f})\n\n" + "\n".join(rows))

    def draw_match_all(self, out: dict[str, Any]) -> None:
        h = self._handles
        fails = [r for r in out["rows"] if r["failure"] is not None]
        lines = [f"**{out['count']} episodes** matched with `{out['role']}` template **{out['template'].name}** "
                 f"(`{out['sha256'][:19]}…`), **{len(fails)} failures**; cached in `matches/`, "
                 "the matches `kdil-studio train --obs fine` uses", "",
                 "| dataset | ep | frame | inliers | inferred | failure |", "|---|---|---|---|---|---|"]
        lines += [f"| {r['dataset']} | {r['episode']} | {r['frame']} | {r['inliers']}/{r['keypoints']} | "
                  f"{r['inferred']} | {r['failure'] or 'ok'} |" for r in out["rows"]]
        h["match_all_info"].content = "\n".join(lines)
        self._set_jumps(out["rows"], out["template"], "Match all")

    def _set_jumps(self, rows: list[dict[str, Any]], template: Any, what: str) -> None:
        """List stored matches in the Jump dropdown (label -> row and the template it matched)."""
        jumps = {f"{FrameKey(r['dataset'], r['episode'], r['frame']).label()} | {r['failure'] or 'ok'}": (r, template)
                 for r in rows}
        self._jumps = jumps
        self._local.syncing = True
        try:
            self._handles["jump"].options = ["-", *jumps]
            self._handles["jump"].value = "-"
        finally:
            self._local.syncing = False
        self._handles["match_info"].content = f"{len(rows)} stored matches of {what}: choose one in *Jump to result*."

    # ---- lifetime

    def _poll_file(self) -> None:
        """Once a second: pick up edits another process made to session.json (e.g. a second
        server), and redraw the job panels from their files."""
        while not self._stopped.wait(1.0):
            for step in (self._refresh_session, self.jobs.refresh):
                try:
                    step()
                except Exception:
                    traceback.print_exc(file=sys.stderr)

    def _refresh_session(self) -> None:
        if self.studio.store.refresh():
            self.redraw_all()
        self._list_runs()

    def _list_runs(self) -> None:
        """The runs whose matches the Inspect tab can show (those with a ``matches.json``)."""
        runs = ["-", *sorted(p.parent.name for p in (self.studio.folder / "runs").glob("*/matches.json"))]
        handle = self._handles["run_matches"]
        if list(handle.options) != runs:
            self._local.syncing = True
            try:
                handle.options = runs
            finally:
                self._local.syncing = False

    def _restore_matches(self) -> None:
        """What a restarted server shows again: the cached "Match all" results of the current object."""
        self._list_runs()
        try:
            out = self.studio.match_all(cached_only=True)
        except KdilError:
            return  # no template yet
        if out["rows"]:
            self.draw_match_all(out)

    def stop(self) -> None:
        """Stop serving (background jobs keep running; a new server finds them again)."""
        self._stopped.set()
        self.jobs.close()
        self.server.stop()


def serve(session: str, host: str = "127.0.0.1", port: int = 8080, root: Path = Path("sessions"),
          block: bool = True, extractor: Any = None, backend: dict[str, Any] | None = None,
          allow_origins: tuple[str, ...] = ()) -> StudioServer:
    """Open or create ``root/<session>/session.json`` and serve the studio on ``host:port``.

    Binds 127.0.0.1 unless ``host`` says otherwise (then a warning: the studio has no
    authentication). With ``block`` it serves until interrupted; otherwise returns the
    running :class:`StudioServer` (stop it with ``.stop()``).

    Args:
        extractor: use this feature extractor instead of the session's backend (tests).
        backend: the backend a *new* session records (``{"name", "weights", "device"}``).
        allow_origins: origins besides the server's own whose pages may connect
            (:mod:`kdil_studio.studio.guard`).
    """
    if host not in ("127.0.0.1", "localhost", "::1"):
        warnings.warn(f"kdil-studio serves on {host}: anyone who can reach this address can edit the session",
                      stacklevel=2)
    check_options(host, port, allow_origins)  # before the session is opened or created
    store = open_or_create(session, Path(root), backend=backend)
    studio = Studio(store, extractor=extractor)
    check_servable(studio)
    app = StudioServer(studio, host=host, port=port, allow_origins=allow_origins)
    if block:
        print(f"kdil-studio: session {store.folder} at {app.url}", flush=True)
        previous = signal.signal(signal.SIGTERM, _interrupt)  # `kill` stops it (and the viewer it started) as Ctrl-C
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            app.stop()
        finally:
            signal.signal(signal.SIGTERM, previous)
    return app


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def export_template(session: str, name: str, out: Path | None = None, root: Path = Path("sessions"),
                    extractor: Any = None) -> Path:
    """Write a copy of the session's template ``name`` (a draft name or object role) as a validated file.

    ``out``: a folder (``<template name>.json`` inside) or a ``.json`` path; default the
    session's ``templates/exports/``.
    """
    from kdil_studio.session.session import Session

    store = Session.open(session, Path(root)).store
    return Studio(store, extractor=extractor).export(name=name, out=out, confined=False)

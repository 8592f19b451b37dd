"""One browser of a running studio: its own view of the session, its panels, its 3D scene.

Each connected browser gets a :class:`ClientUI`: a :class:`~kdil_studio.studio.model.Studio`
view (its frame, object, selected keypoint, colour mode), the Scene, Annotate and Inspect
panels built on ``client.gui`` and its cloud and markers on ``client.scene``. Template
edits are shared: every browser redraws them.

Events are applied in the order the browser sent them: each callback is an ``async``
function that viser runs on its event loop in message order; it reads the values the event
needs right then (frozen in a closure) and queues the work on this browser's one worker
thread. So "select keypoint 3, type a name, Enter" renames keypoint 3, however fast the
three arrive, and every edit names the keypoint it targets (its index and the name the
browser showed), never "whatever is selected when the thread pool gets to it".
"""

from __future__ import annotations

import html
import queue
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from kdil_studio.errors import KdilError, os_error_message
from kdil_studio.session.templates import draft_views
from kdil_studio.studio.events import Change, Click
from kdil_studio.studio.model import MATCHED_VIEWS
from kdil_studio.studio.panels.annotate import AnnotatePanel
from kdil_studio.studio.panels.inspect import (KEYPOINT_COLOR, METHODS, SELECTED_COLOR, FINE_COLOR, SURFACE_COLOR,
                                               VIEW_COLOR, InspectPanel, scale_html)
from kdil_studio.studio.panels.scene import NONE, ScenePanel
from kdil_studio.studio.scene import FrameKey

if TYPE_CHECKING:
    from kdil_studio.studio.app import StudioServer

CAMERA_SAVE_S = 0.5
"""A moved browser camera is saved to the session this long after it stops moving."""


def _wxyz(rotation: np.ndarray) -> np.ndarray:
    import viser.transforms as vtf

    return vtf.SO3.from_matrix(np.asarray(rotation, dtype=np.float64)).wxyz


def neutral(colors: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 grey of each colour's luminance, squeezed into [90, 190]: a cloud that no marker colour clashes with."""
    lum = colors.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    grey = (90 + lum * (100 / 255)).astype(np.uint8)
    return np.repeat(grey[:, None], 3, axis=1)


class ClientUI:
    """The studio in one browser (see the module docstring). ``view`` is its Studio view."""

    def __init__(self, app: StudioServer, client: Any) -> None:
        self.app = app
        self.client = client
        self.view = app.studio.view()
        self.timings_ms: dict[str, float] = {}
        """Wall time of this browser's last click and frame switch until drawn (sent), milliseconds."""
        self._pending: dict[str, float] = {}
        """Timings started and not yet drawn: name -> perf_counter() at the start."""
        self._queue: queue.Queue[tuple[Callable[[], Any], Any] | None] = queue.Queue()
        self._worker = threading.Thread(target=self._work, daemon=True, name=f"kdil-client-{client.client_id}")
        self._draw_lock = threading.RLock()
        self._cloud_node: Any = None
        self._cloud_key: tuple | None = None
        self._gizmo: Any = None
        self._jumps: dict[str, tuple[dict[str, Any], Any]] = {}
        """Jump label -> (stored row, the template it matched)."""
        self._camera_timer: threading.Timer | None = None
        self._closed = False
        self._target_name: str | None = None
        """The name of the keypoint this browser selected: the one its edits target (worker thread only)."""
        self._typed_lock = threading.Lock()
        self._typed = ""
        self._shown_selection: tuple[int, str] | None = None
        """(index, name) of the keypoint the panels last showed selected."""
        """The keypoint name field as this browser last typed it or the server last filled it."""
        self._build()
        self.view.on_change(self._on_change)
        self._worker.start()

    def start(self) -> None:
        """Draw this browser's first view (on its worker, like everything it shows)."""
        def first() -> None:
            try:
                self.redraw_all()
                self.restore_matches()
                self.frame_camera()
            except KdilError as exc:
                self.notify("could not show the session", str(exc))
        self._queue.put((first, None))

    # ---- events in order

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            fn, _ = item
            try:
                fn()
            except Exception:
                if self._closed:  # the browser left while we drew for it: nothing to tell
                    continue
                self._report()

    def _report(self) -> None:
        """Tell this browser about the exception being handled: a KdilError as its one line, a bug with its type."""
        try:
            raise
        except KdilError as exc:
            self.notify("error", str(exc))
        except OSError as exc:  # the machine's, not a bug: a full disk, no permission
            print(f"studio: could not save: {os_error_message(exc)}", file=sys.stderr)
            self.notify("could not save", os_error_message(exc))
        except Exception as exc:  # a bug: say so without a traceback in the page
            traceback.print_exc(file=sys.stderr)
            self.notify("internal error", f"{type(exc).__name__}: {exc} (details in the server log)")

    def _bind(self, register: Callable[[Callable], Any], make: Callable[[Any], Callable[[], Any] | None]) -> None:
        """Register an in-order callback: ``make(event)`` runs on viser's event loop as the event
        arrives and returns the work (or None); the work runs on this browser's worker, in order.
        Events the server caused itself (a value it set: no client) are ignored."""
        async def on_event(event: Any) -> None:
            if getattr(event, "client", None) is None:
                return
            work = make(event)
            if work is not None:
                self._queue.put((work, event))
        register(on_event)

    def wait_idle(self, timeout: float = 30.0) -> None:
        """Block until every queued event of this browser has been applied (tests)."""
        done = threading.Event()
        self._queue.put((done.set, None))
        if not done.wait(timeout):
            raise TimeoutError("the browser's events were not applied in time")

    def close(self) -> None:
        self._closed = True
        self._queue.put(None)
        if self._camera_timer is not None:
            self._camera_timer.cancel()
        self.view.close()

    def notify(self, title: str, body: str, color: str = "red") -> None:
        try:
            self.client.add_notification(title, body, auto_close_seconds=8.0, color=color)
        except Exception:  # a client that just left
            pass

    # ---- panels

    def _build(self) -> None:
        app, st, gui = self.app, self.view, self.client.gui
        datasets = st.datasets()
        key = st.key
        view = st.data["view"]
        with app.tab_scene:
            self.scene = ScenePanel(gui, datasets, key.dataset if key else "", [c.name for c in self.cameras()],
                                    st.data["cloud"]["cameras"], st.color_mode, 1000 * view["point_size"])
        with app.tab_annotate:
            self.annotate = AnnotatePanel(gui, view)
        with app.tab_inspect:
            self.inspect = InspectPanel(gui)
        self._wire()

    def _wire(self) -> None:
        s, a, i, st, bind = self.scene, self.annotate, self.inspect, self.view, self._bind

        def later(fn: Callable[..., Any], *args: Any) -> Callable[[], Any]:
            return lambda: fn(*args)

        bind(s.dataset.on_update, lambda e: None if s.dataset.value == NONE else later(self.set_frame, s.dataset.value))
        bind(s.episode.on_update, lambda e: later(self.set_frame, None, int(s.episode.value)))
        bind(s.frame.on_update, lambda e: later(self.set_frame, None, None, int(s.frame.value)))
        bind(s.object.on_update, lambda e: None if s.object.value == NONE else later(st.set_object, s.object.value))
        bind(s.color_mode.on_update, lambda e: later(st.set_view, **{"color_mode": s.color_mode.value}))
        bind(s.point_size.on_update, lambda e: later(st.set_view, point_size=s.point_size.value / 1000.0))
        for box in s.cameras.values():
            bind(box.on_update, lambda e: later(st.set_cameras, s.chosen_cameras()))
        bind(s.show_frustums.on_update, lambda e: later(self.draw_static))
        bind(s.show_workspace.on_update, lambda e: later(self.draw_static))
        bind(s.frame_object.on_click, lambda e: later(self.frame_object))
        bind(self.client.scene.on_click(), lambda e: later(
            self.click_event, Click(tuple(e.ray_origin), tuple(e.ray_direction), e.client), s.click_mode.value)
            if e.ray_origin is not None else None)
        # Annotate: every edit carries the keypoint it targets (index + the name shown), read now.
        bind(a.keypoint.on_update, lambda e: later(self._select, self._chosen(a.keypoint.value)))
        bind(a.kp_name.on_update, lambda e: self._set_typed(a.kp_name.value))
        bind(a.name_form.on_submit, lambda e: later(self._save_name, a.template_name.value))
        bind(a.save_name.on_click, lambda e: later(self._save_name, a.template_name.value))
        bind(a.kp_form.on_submit, lambda e: later(self._rename, self._typed))
        bind(a.rename.on_click, lambda e: later(self._rename, self._typed))
        bind(a.part_form.on_submit, lambda e: later(self._set_part, a.part.value))
        bind(a.set_part.on_click, lambda e: later(self._set_part, a.part.value))
        bind(a.kp_buttons.on_click, lambda e: later(self._kp_button, a.kp_buttons.value))
        bind(a.undo_redo.on_click, lambda e: later(self._history, a.undo_redo.value))
        bind(a.match_views.on_click, lambda e: later(self._views_by_matching))
        bind(a.align_surface.on_update, lambda e: later(st.set_align_surface, bool(a.align_surface.value)))
        bind(a.gizmo.on_update, lambda e: later(self.draw_keypoints))
        bind(a.shipped.on_click, lambda e: later(st.start_from_template))
        bind(a.sample.on_click, lambda e: later(self._sample, int(a.fps_k.value), a.weights(), int(a.fps_seed.value)))
        bind(a.export.on_click, lambda e: later(self._export))
        # Inspect
        bind(i.keypoint.on_update, lambda e: later(self._select, self._chosen(i.keypoint.value)))
        bind(i.heatmap.on_click, lambda e: later(self.show_heatmap))
        bind(i.match.on_click, lambda e: later(st.run_match))
        for box in (*i.show.values(), i.links, i.labels):
            bind(box.on_update, lambda e: later(self.draw_match))
        bind(i.match_all.on_click, lambda e: later(self._match_all))
        bind(i.jump.on_update, lambda e: later(self._jump, i.jump.value))
        bind(i.run_matches.on_update, lambda e: later(self._run_matches, i.run_matches.value))
        if self.client.camera is not None:
            self.client.camera.on_update(self._on_camera)

    def cameras(self) -> list[Any]:
        """The cameras of this view's episode."""
        key = self.view.key
        if key is None:
            return []
        try:
            return self.view.dataset(key.dataset).episode(key.episode).cameras
        except KdilError:
            return []

    @staticmethod
    def _chosen(label: str) -> tuple[int, str] | None:
        """(index, name) of a keypoint dropdown label ``"3: rim"``; None for "-"."""
        if label == NONE:
            return None
        index, name = label.split(": ", 1)
        return int(index), name

    # ---- actions (run on the worker, in order)

    def _set_typed(self, text: str) -> None:
        with self._typed_lock:
            self._typed = text

    def _fill_name(self, text: str) -> None:
        """Show ``text`` in the keypoint name field (what Enter then renames to)."""
        with self._typed_lock:
            self._typed = text
            self.annotate.kp_name.value = text

    def _target(self) -> tuple[int, str]:
        """(index, name) of the keypoint this browser's edits target: the one it selected."""
        i = self.view.selected
        if i is None or self._target_name is None:
            raise KdilError("select a keypoint in the Keypoint dropdown first")
        return i, self._target_name

    def _select(self, chosen: tuple[int, str] | None) -> None:
        """Select keypoint ``chosen`` (index, the name the browser showed there) or none."""
        self._target_name = None if chosen is None else chosen[1]
        self.view.set_view(selected_keypoint=None if chosen is None else chosen[0])

    def select(self, i: int | None) -> None:
        """Select keypoint ``i`` in this browser, as its Keypoint dropdown does (queued in order)."""
        self._queue.put((lambda: self._set_selected(i), None))

    def _set_selected(self, i: int | None) -> None:
        """Select keypoint ``i`` of the draft as it is now (after this browser's own edit)."""
        kps = self.view.draft()["keypoints"]
        self._select(None if i is None or not 0 <= i < len(kps) else (i, kps[i]["name"]))

    def _rename(self, name: str) -> None:
        i, old = self._target()
        self.view.rename_keypoint(i, name, expect=old)
        self._target_name = name.strip()

    def _set_part(self, part: str) -> None:
        i, name = self._target()
        self.view.set_part(i, part, expect=name)

    def _save_name(self, name: str) -> None:
        if not name.strip():
            self.sync_gui()  # the field shows the session's name again
            self.notify("name not changed", "a template name must not be empty", color="yellow")
            return
        self.view.rename_template(name)
        self.notify("template name saved", f"{self.view.role}: {name.strip()}", color="green")

    def _kp_button(self, action: str) -> None:
        st = self.view
        if action == "Clear":
            st.clear_template()
            self._set_selected(None)
            return
        i, name = self._target()
        if action == "Drop views":
            n = st.drop_views(i, expect=name)
            self.notify("views dropped" if n else "no views", f"{name}: {n} views dropped; its feature is its own "
                        "frame's" if n else f"{name} has no views to drop", color="green" if n else "yellow")
            return
        if action == "Delete":
            st.delete_keypoint(i, expect=name)
            n = len(st.draft()["keypoints"])
            self._set_selected(min(i, n - 1) if n else None)
        else:
            j = i - 1 if action == "Up" else i + 1
            self._set_selected(st.reorder_keypoint(i, j, expect=name))

    def _views_by_matching(self) -> None:
        self.notify("matching for views", f"the template on up to {MATCHED_VIEWS} other training episodes…",
                    color="blue")
        keys = self.view.add_views_by_matching()
        if keys:
            self.notify("views added", "matched on " + ", ".join(k.label() for k in keys)
                        + "; each keypoint's feature is now the mean over its views", color="green")
        else:
            self.notify("no views", "the template matched on none of those frames", color="yellow")

    def _history(self, action: str) -> None:
        done = self.view.undo() if action == "Undo" else self.view.redo()
        if not done:
            self.notify(f"nothing to {action.lower()}", f"the history has no step to {action.lower()}",
                        color="yellow")

    def _sample(self, k: int, weights: tuple[float, float, float], seed: int) -> None:
        self.view.sample(k=k, weights=weights, seed=seed)
        self._set_selected(0)

    def _export(self) -> None:
        st = self.view
        path = st.export()
        rel = path.relative_to(st.folder) if path.is_relative_to(st.folder) else path
        self.annotate.export_info.content = f"**wrote** `{rel}` (validated, {time.strftime('%H:%M:%S')})"
        self.notify("exported", f"wrote {rel}", color="green")

    def _match_all(self) -> None:
        bar = self.inspect.progress
        bar.visible, bar.value = True, 0.0

        def progress(done: int, total: int) -> None:
            bar.value = 100.0 * done / max(total, 1)
        try:
            out = self.view.match_all(progress=progress)
        finally:
            bar.visible = False
        self.draw_match_all(out)

    def _jump(self, label: str) -> None:
        chosen = self._jumps.get(label)
        if chosen is not None:
            self.view.show_stored(*chosen)

    def _run_matches(self, run: str) -> None:
        if run == NONE:
            return
        st = self.view
        data = st.run_matches(run)
        role = st.role if st.role in data["roles"] else data["roles"][-1]
        rows = [{"dataset": r["dataset"], "episode": r["episode"], "frame": r["frame"], "result": r["results"][role],
                 "failure": None} for r in data["rows"]]
        self._set_jumps(rows, data["templates"][role], f"run {run} ({data['source']}, {role})")

    def _on_camera(self, camera: Any) -> None:
        """Save where this browser looks, once it stops moving (a reload or restart opens there)."""
        if self._camera_timer is not None:
            self._camera_timer.cancel()
        position, look_at = tuple(float(x) for x in camera.position), tuple(float(x) for x in camera.look_at)
        self._camera_timer = threading.Timer(CAMERA_SAVE_S, self._queue.put,
                                             args=((lambda: self.view.save_camera(position, look_at), None),))
        self._camera_timer.daemon = True
        self._camera_timer.start()

    def _start(self, name: str) -> None:
        self._pending[name] = time.perf_counter()

    def _drawn(self) -> None:
        """Close the timings started before this redraw."""
        now = time.perf_counter()
        for name, t0 in list(self._pending.items()):
            self.timings_ms[name] = 1000 * (now - t0)
        self._pending.clear()

    def set_frame(self, dataset: str | None = None, episode: int | None = None, frame: int | None = None) -> None:
        """Show another frame (its timing closes once its cloud is drawn)."""
        self._start("frame_switch")
        self.view.set_frame(dataset=dataset, episode=episode, frame=frame)
        self.view.prefetch(self.view.neighbours())

    def show_heatmap(self, keypoint: int | None = None) -> None:
        """Colour the cloud by similarity to keypoint ``keypoint`` (default the selected one; the
        Inspect tab's chooser selects)."""
        st = self.view
        if keypoint is not None:
            self._set_selected(keypoint)
        if st.color_mode != "similarity":
            st.set_view(color_mode="similarity")  # redraws the cloud
        else:
            self.draw_cloud()

    def click_event(self, event: Click, mode: str) -> None:
        """What a click in the 3D view does in ``mode`` (one of the Scene tab's *Click does*)."""
        self._start("click")  # closed once the new keypoint is drawn
        st = self.view
        changed = None
        if mode == "add keypoint":
            role = st.role
            changed = st.add_keypoint_at(event.ray_origin, event.ray_direction, role=role)
            if changed is None:
                self.notify("no keypoint added", f"the click hit no point of the selected object `{role}` "
                            "(table, background or another object); click on its bright points", color="yellow")
            else:
                self._set_selected(changed)
        elif mode == "add view of keypoint":
            i, name = self._target()
            role = st.role
            changed = st.add_view_at(event.ray_origin, event.ray_direction, i, role=role, expect=name)
            if changed is None:
                self.notify("no view added", f"the click hit no point of the selected object `{role}`", color="yellow")
            else:
                n = len(st.draft()["keypoints"])
                self._set_selected(changed + 1 if changed + 1 < n else changed)
        elif mode == "select object":
            changed = st.select_object_at(event.ray_origin, event.ray_direction)
            if changed is None:
                self.notify("no object there", "that point belongs to no object (table or background)", color="yellow")
        if changed is None:
            self._drawn()  # nothing to draw: the click's time is its pick

    def click(self, origin: tuple[float, float, float], direction: tuple[float, float, float]) -> None:
        """A scripted click in the current *Click does* mode (what a browser click does)."""
        self.click_event(Click(origin, direction), self.scene.click_mode.value)

    def frame_camera(self) -> None:
        """Point the browser where it last looked (the session's saved camera), else at the object."""
        saved = self.view.data["view"].get("camera")
        if saved and self.client.camera is not None:
            self.client.camera.up_direction = (0.0, 0.0, 1.0)
            self.client.camera.position, self.client.camera.look_at = tuple(saved["position"]), tuple(saved["look_at"])
        else:
            self.frame_object()

    def frame_object(self) -> None:
        """Point the browser at the current object from the front-right, at 3 times its size."""
        cam = self.client.camera
        if cam is None:  # no browser
            return
        cam.up_direction = (0.0, 0.0, 1.0)
        ws = self.view.data["cloud"]["workspace"]
        centre = (np.asarray(ws["lower"], np.float64) + np.asarray(ws["upper"], np.float64)) / 2
        size = 0.25
        try:
            pts = self.view.scene().cloud.points[self.view.object_mask()]
            if len(pts):
                centre = (pts.min(0) + pts.max(0)) / 2
                size = float(np.linalg.norm(pts.max(0) - pts.min(0)))
        except KdilError:
            pass
        distance = max(3.0 * size, 0.35)
        offset = np.array([0.75, -0.45, 0.55]) / np.linalg.norm([0.75, -0.45, 0.55]) * distance
        cam.position = tuple(centre + offset)
        cam.look_at = tuple(centre)

    # ---- drawing

    def _on_change(self, what: Change) -> None:
        """Redraw on this browser's worker (after the events queued before), whoever changed what."""
        self._queue.put((lambda: self._redraw(what), None))

    def _redraw(self, what: Change) -> None:
        with self._draw_lock:
            self._draw(what)
            self._drawn()

    def _draw(self, what: Change) -> None:
        if what in (Change.SCENE, Change.CLOUD):
            self.redraw_all()
            return
        if what is not Change.MATCH:
            self.sync_gui()
        self.draw_cloud()
        self.draw_keypoints()
        self.draw_match()
        if what is Change.TEMPLATE:
            self.app.jobs.train.describe_plan()

    def refresh(self, redraw: bool) -> None:
        """Once a second (the server's poll): list the runs again and, when another process changed
        the session file, redraw everything (queued, like every drawing of this browser)."""
        self._queue.put(((lambda: (self.redraw_all(), self.list_runs())) if redraw else self.list_runs, None))

    def redraw_all(self) -> None:
        with self._draw_lock:
            self.sync_gui()
            self.draw_static()
            self.draw_cloud()
            self.draw_keypoints()
            self.draw_match()

    def _follow_selection(self, names: list[str]) -> None:
        """Keep this browser's selection on *its* keypoint when another browser reorders (follow the
        name) or deletes it (select none); a fresh selection takes the name at its index."""
        st, sel, target = self.view, self.view.selected, self._target_name
        if sel is not None and not 0 <= sel < len(names):
            sel = None
        if target is not None and (sel is None or names[sel] != target):
            sel = names.index(target) if target in names else None
        if sel != st.selected:
            st.current["selected_keypoint"] = sel  # this view only: no event, we are drawing it now
        self._target_name = None if sel is None else names[sel]

    def sync_gui(self) -> None:
        """Make every value of this browser's panels show its view and the session."""
        st, s, a, i = self.view, self.scene, self.annotate, self.inspect
        key = st.key
        if key is None:
            s.info.content = (f"**No dataset** in `{st.folder}`: import recordings with `kdil-studio import ... "
                              f"--session {st.name}` (or put a `.zarr` there) and restart.")
            return
        ds = st.dataset(key.dataset)
        s.episode.max = max(len(ds) - 1, 1)
        s.frame.max = max(ds.episode(key.episode).length - 1, 1)
        s.dataset.value, s.episode.value, s.frame.value = key.dataset, key.episode, key.frame
        scene = st.scene()
        s.object.options = st.roles(scene) or [NONE]
        s.object.value = st.role
        s.color_mode.value = st.color_mode
        s.point_size.value = 1000 * st.data["view"]["point_size"]
        chosen = st.data["cloud"]["cameras"]
        for name, box in s.cameras.items():
            box.value = not chosen or name in chosen
        draft = st.draft()
        a.template_name.value = draft["name"]
        a.align_surface.value = draft.get("align_surface", True)
        kps = draft["keypoints"]
        self._follow_selection([kp["name"] for kp in kps])
        options = [f"{j}: {kp['name']}" for j, kp in enumerate(kps)] or [NONE]
        sel = st.selected
        sel_label = options[sel] if sel is not None and 0 <= sel < len(kps) else NONE
        before = self._shown_selection
        self._shown_selection = self._chosen(sel_label)
        for dropdown in (a.keypoint, i.keypoint):
            dropdown.options = options
            dropdown.value = sel_label
        # The name field follows the selection unless the user typed something else in it.
        with self._typed_lock:
            typed = self._typed
        if self._shown_selection != before and (not typed or before is None or typed == before[1]):
            self._fill_name(kps[sel]["name"] if sel_label != NONE else "")
        if self._shown_selection != before:
            a.part.value = (kps[sel].get("part") or "") if sel_label != NONE else ""
        rows = ["| # | name | part | views | x mm | y mm | z mm |", "|---|---|---|---|---|---|---|"]
        rows += [f"| {j} | {kp['name']} | {kp.get('part') or '-'} | {draft_views(kp)} | "
                 + " | ".join(f"{1000 * c:.1f}" for c in kp["position"]) + " |" for j, kp in enumerate(kps)]
        src = draft.get("source")
        where = "" if not src else f" from {src['template']}" if "template" in src else \
            f" from `{src['dataset']}` episode {src['episode']} frame {src['frame']}"
        status = next(t for t in st.templates_status() if t["role"] == st.role)
        file = f"`templates/{st.role}.json` `{status['sha256'][:19]}…` (what training uses)" if status["sha256"] else \
            f"no `templates/{st.role}.json` yet: training needs at least 3 keypoints"
        a.table.content = f"**{draft['name']}** ({st.role}): {len(kps)} keypoints{where}; {file}\n\n" + "\n".join(rows)
        if st.color_mode == "similarity" and sel_label != NONE:
            i.scale.content = scale_html(f"Heatmap: similarity to keypoint <b>{html.escape(sel_label)}</b> of "
                                         f"<code>{html.escape(st.role)}</code>")
        elif st.color_mode == "similarity":
            i.scale.content = scale_html("Heatmap: select a keypoint to show")
        else:
            i.scale.content = ""
        mask = st.object_mask()
        t = scene.timings_ms
        s.info.content = (
            f"`{key.dataset}` episode {key.episode} frame {key.frame}: **{len(scene.cloud):,} points** "
            f"(voxel {1000 * st.data['cloud']['voxel']:.0f} mm), object `{st.role}` {int(mask.sum()):,} points "
            f"({'segmentation' if scene.from_segmentation else 'plane removal + clustering'}); "
            f"built in {sum(t.values()):.0f} ms; backend `{st.data['backend']['name']}`")

    def draw_static(self) -> None:
        """Base frame, workspace box, camera frustums."""
        api, st, s = self.client.scene, self.view, self.scene
        api.add_frame("/base", axes_length=0.1, axes_radius=0.003)
        ws = st.data["cloud"]["workspace"]
        lo, hi = np.asarray(ws["lower"], np.float32), np.asarray(ws["upper"], np.float32)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        api.add_line_segments("/workspace", corners[np.array(edges)], (120, 120, 120), thickness=0.002,
                              visible=bool(s.show_workspace.value))
        cameras = self.cameras()
        enabled = set(st.data["cloud"]["cameras"]) or {c.name for c in cameras}
        for cam in cameras:
            fov = 2 * np.arctan(cam.height / (2 * cam.fy))
            api.add_camera_frustum(
                f"/cameras/{cam.name}", fov=float(fov), aspect=cam.width / cam.height, scale=0.08,
                thickness=0.002, color=(200, 60, 60) if cam.name in enabled else (150, 150, 150),
                wxyz=_wxyz(cam.T_base_cam[:3, :3]), position=cam.T_base_cam[:3, 3].astype(np.float64),
                visible=bool(s.show_frustums.value))
            api.add_label(f"/cameras/{cam.name}/label", cam.name, font_screen_scale=0.8,
                          visible=bool(s.show_frustums.value))

    def match_shown(self) -> bool:
        """True when this view shows a match result on its current frame."""
        return self.view.last_match is not None and self.view.last_match_key == self.view.key

    def cloud_colors(self) -> np.ndarray:
        """(N, 3) uint8 colours of the current cloud: the colour mode, dimmed outside the object,
        grey while a match result is shown (so its markers read on any object)."""
        from kdil_studio.features.similarity import colormap

        st = self.view
        scene = st.scene()
        mode = st.color_mode
        if mode == "similarity":
            try:
                return colormap(st.heatmap())
            except KdilError as exc:
                self.notify("no heatmap", str(exc), color="yellow")
                mode = "rgb"
        colors = scene.pca_colors() if mode == "pca" else scene.cloud.colors
        if self.match_shown():
            colors = neutral(colors)
        role = st.role
        if role in scene.roles:  # dim everything outside the object mask, so the mask is visible
            outside = ~scene.object_mask(role)
            colors = colors.copy()
            colors[outside] = (colors[outside] * 0.55).astype(np.uint8)
        return colors

    def draw_cloud(self) -> None:
        t0 = time.perf_counter()
        st = self.view
        scene = st.scene()
        colors = self.cloud_colors()
        size = float(st.data["view"]["point_size"])
        key = (scene.key, len(scene.cloud), size)
        if self._cloud_node is not None and self._cloud_key == key:
            self._cloud_node.colors = colors  # repaint only: no geometry resent
        else:
            self._cloud_node = self.client.scene.add_point_cloud(
                "/cloud", scene.cloud.points, colors, point_size=size, precision="float32", point_shape="circle",
                point_shading="flat")
            self._cloud_key = key
        self.timings_ms["cloud_paint"] = 1000 * (time.perf_counter() - t0)

    def draw_keypoints(self) -> None:
        """The draft's keypoints where they were picked: gold on their own frame (the selected one
        magenta); on other frames grey, or hidden while a match is shown (the match's markers stand
        there), and their views on this frame turquoise (the selected keypoint's magenta)."""
        st, api = self.view, self.client.scene
        draft = st.draft()
        kps = draft["keypoints"]
        sel = st.selected
        api.remove_by_name("/keypoints")
        if self._gizmo is not None:
            self._gizmo.remove()
            self._gizmo = None
        src = draft.get("source")
        key = st.key
        here = src is None or "template" not in src and key.names(src)
        if kps and not here:
            self._draw_views(kps, sel, key)
        if not kps or (not here and self.match_shown()):
            return
        pts = np.asarray([kp["position"] for kp in kps], np.float32)
        colors = np.tile(np.array(KEYPOINT_COLOR if here else (180, 180, 180), np.uint8), (len(kps), 1))
        if sel is not None and 0 <= sel < len(kps):
            colors[sel] = SELECTED_COLOR
        api.add_point_cloud("/keypoints/markers", pts, colors, point_size=0.012, precision="float32",
                            point_shape="circle", point_shading="flat")
        for j, kp in enumerate(kps):
            api.add_label(f"/keypoints/label_{j}", f"{j} {kp['name']}", position=tuple(kp["position"]),
                          font_screen_scale=0.7)
        if self.annotate.gizmo.value and sel is not None and 0 <= sel < len(kps) and here:
            gizmo = api.add_transform_controls("/gizmo", scale=0.08, disable_rotations=True,
                                               position=tuple(kps[sel]["position"]))
            index, name = int(sel), kps[sel]["name"]
            self._bind(gizmo.on_drag_end, lambda e: (lambda p=np.asarray(gizmo.position, np.float32):
                                                     st.move_keypoint(index, p, expect=name)))
            self._gizmo = gizmo

    def _draw_views(self, kps: list[dict[str, Any]], sel: int | None, key: FrameKey) -> None:
        """Markers and labels of the keypoints' views made on frame ``key``."""
        api = self.client.scene
        shown = [(j, kp["name"], v["position"]) for j, kp in enumerate(kps) for v in kp.get("views", [])
                 if key.names(v)]
        if not shown:
            return
        colors = np.array([SELECTED_COLOR if j == sel else VIEW_COLOR for j, _, _ in shown], np.uint8)
        api.add_point_cloud("/keypoints/views", np.asarray([p for _, _, p in shown], np.float32), colors,
                            point_size=0.012, precision="float32", point_shape="circle", point_shading="flat")
        for j, name, p in shown:
            api.add_label(f"/keypoints/view_{j}", f"{j} {name} (view)", position=tuple(p), font_screen_scale=0.7)

    def draw_match(self) -> None:
        """The shown match: a marker per keypoint and method (each toggled, each labelled), links
        template → fine on demand, and a table: status, inlier or outlier, error against the
        ground truth where the dataset knows it."""
        st, api, i = self.view, self.client.scene, self.inspect
        api.remove_by_name("/match")
        if not self.match_shown():
            i.match_info.content = "Press **Match this frame** to compare top-1, coarse and fine here."
            return
        result, template = st.last_match, st.last_match_template
        names = template.names
        shown = {"top1": result.top1_positions, "coarse": result.coarse_positions, "fine": result.positions}
        for key, label, color in METHODS:
            pts = shown[key]
            if pts is None or not i.show[key].value:
                continue
            pts = np.asarray(pts, np.float32)
            api.add_point_cloud(f"/match/{key}", pts, color, point_size=0.014 if key == "fine" else 0.01,
                                precision="float32", point_shape="diamond", point_shading="flat")
            if i.labels.value:
                for j, p in enumerate(pts):
                    api.add_label(f"/match/{key}_label_{j}", f"{names[j]} {label}", position=tuple(map(float, p)),
                                  font_screen_scale=0.6)
        aligned = template.surface is not None and result.fine_transform is not None
        if aligned and i.show["fine"].value:
            api.add_point_cloud("/match/surface", result.fine_transform.apply(template.surface), SURFACE_COLOR,
                                point_size=0.003, precision="float32", point_shading="flat")
        if i.links.value:
            api.add_line_segments("/match/links", np.stack([template.positions, result.positions], axis=1),
                                  FINE_COLOR, thickness=0.0015)
        truth = st.truth()
        disp = result.displacement()
        head = "| # | name | status | RANSAC | feat. dist | c→f mm |"
        if truth is not None:
            head += " error mm t1 / c / f |"
        rows = [head, "|" + "---|" * (head.count("|") - 1)]
        for j, name in enumerate(names):
            fd = result.feature_distance[j]
            ransac = "–" if result.method == "top1" or result.transform is None else \
                "inlier" if result.inliers[j] else "**outlier**"
            row = (f"| {j} | {name} | {result.status[j].value} | {ransac} | {'-' if np.isnan(fd) else f'{fd:.3f}'} | "
                   f"{'-' if np.isnan(disp[j]) else f'{1000 * disp[j]:.1f}'} |")
            if truth is not None:
                row += " " + " / ".join("-" if shown[k] is None else f"{1000 * np.linalg.norm(shown[k][j] - truth[j]):.0f}"
                                        for k in ("top1", "coarse", "fine")) + " |"
            rows.append(row)
        if result.transform is not None:
            tr = result.transform
            rot = np.asarray(tr.rotation)
            angle = np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1)))
            sim3 = (f"Sim3: scale **{tr.scale:.3f}**, rotation {angle:.1f}°, translation "
                    f"({', '.join(f'{1000 * c:.0f}' for c in np.asarray(tr.translation))}) mm")
        else:
            sim3 = "**no transform** (coarse failed: fallback to top-1)"
        t = result.timings_ms
        gt = "" if truth is None else (
            f"; mean error vs ground truth: fine **{1000 * np.linalg.norm(result.positions - truth, axis=1).mean():.1f} mm**")
        i.match_info.content = (
            f"`{template.name}` on `{st.last_match_key.label()}`: {sim3}; RANSAC inliers "
            f"**{int(result.inliers.sum())}/{len(names)}**{gt}; total {t['total']:.0f} ms (top-1 {t['top1']:.0f}, "
            f"candidates {t['candidates']:.0f}, RANSAC {t['ransac']:.0f}, fine {t['fine']:.0f})"
            + ("; fine aligned the template's surface (drawn with the fine keypoints)" if aligned else "")
            + "\n\n" + "\n".join(rows))

    def draw_match_all(self, out: dict[str, Any]) -> None:
        fails = [r for r in out["rows"] if r["failure"] is not None]
        lines = [f"**{out['count']} episodes** matched with `{out['role']}` template **{out['template'].name}** "
                 f"(`{out['sha256'][:19]}…`), **{len(fails)} failures**; cached in `matches/`, "
                 "the matches `kdil-studio train --obs fine` uses", "",
                 "| dataset | ep | frame | inliers | inferred | failure |", "|---|---|---|---|---|---|"]
        lines += [f"| {r['dataset']} | {r['episode']} | {r['frame']} | {r['inliers']}/{r['keypoints']} | "
                  f"{r['inferred']} | {r['failure'] or 'ok'} |" for r in out["rows"]]
        self.inspect.match_all_info.content = "\n".join(lines)
        self._set_jumps(out["rows"], out["template"], "Match all")

    def _set_jumps(self, rows: list[dict[str, Any]], template: Any, what: str) -> None:
        """List stored matches in the Jump dropdown (label -> row and the template it matched)."""
        self._jumps = {f"{FrameKey(r['dataset'], r['episode'], r['frame']).label()} — {r['failure'] or 'ok'}":
                       (r, template) for r in rows}
        self.inspect.jump.options = [NONE, *self._jumps]
        self.inspect.jump.value = NONE
        if not self.match_shown():
            self.inspect.match_info.content = f"{len(rows)} stored matches of {what}: choose one in *Jump to result*."

    def list_runs(self) -> None:
        """The runs whose matches the Inspect tab can show (those with a ``matches.json``)."""
        runs = [NONE, *sorted(p.parent.name for p in (self.view.folder / "runs").glob("*/matches.json"))]
        if list(self.inspect.run_matches.options) != runs:
            self.inspect.run_matches.options = runs

    def restore_matches(self) -> None:
        """What a restarted server shows again: the cached "Match all" results of the current object."""
        self.list_runs()
        try:
            out = self.view.match_all(cached_only=True)
        except KdilError:
            return  # no template yet
        if out["rows"]:
            self.draw_match_all(out)

"""Two browsers on one studio, without a browser: two websocket clients speaking viser's wire
protocol (msgpack messages, the ones a page sends) to a live server.

Each has its own view (frame, selected keypoint); their rapid "select, type, Rename" events
land on the keypoint each one named, in the order it sent them.
"""

from __future__ import annotations

import threading
import time

import msgspec.msgpack
import numpy as np
import pytest
import viser
from websockets.sync.client import connect

from kdil_studio.studio.app import serve
from test_studio_browser import free_port, wait_for
from test_studio_state import extractor, make_session, studio_data  # noqa: F401  (shared fixtures)


class WireClient:
    """A websocket client that connects like a viser page and sends GUI events; it drains what the server sends."""

    def __init__(self, url: str) -> None:
        ws_url = url.replace("http://", "ws://")
        self.ws = connect(ws_url, subprotocols=[f"viser-v{viser.__version__}"], origin=url, max_size=None,
                          open_timeout=30)
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()
        # A page counts as connected once it reports its camera.
        self.ws.send(msgspec.msgpack.encode({"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0],
                                    "position": [1.0, -0.5, 0.6], "fov": 0.9, "near": 0.01, "far": 100.0,
                                    "image_height": 720, "image_width": 1280, "look_at": [0.5, 0.0, 0.05],
                                    "up_direction": [0.0, 0.0, 1.0]}))

    def _drain(self) -> None:
        try:
            while True:
                self.ws.recv()
        except Exception:  # closed
            return

    def update(self, handle, value) -> None:
        """What a page sends when the user changes an input (or clicks a button: value True)."""
        self.ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid,
                                    "updates": {"value": value}}))

    def submit(self, form) -> None:
        """What a page sends on Enter in a form's text input."""
        self.ws.send(msgspec.msgpack.encode({"type": "GuiFormSubmitMessage", "uuid": form._impl.uuid}))

    def close(self) -> None:
        self.ws.close()


@pytest.fixture
def two_clients(tmp_path, studio_data, extractor):  # noqa: F811
    make_session(tmp_path, "two", studio_data)
    app = serve("two", port=free_port(), root=tmp_path, block=False, extractor=extractor)
    clients = []
    try:
        clients = [WireClient(app.url), WireClient(app.url)]
        uis = wait_for(lambda: len(app.clients()) == 2 and app.clients(), timeout=60, what="two client views")
        yield app, clients, uis
    finally:
        for c in clients:
            c.close()
        app.stop()


def test_rapid_select_type_rename_from_two_clients_lands_on_the_named_keypoints(two_clients):
    app, (a, b), (ua, ub) = two_clients
    ua.view.sample(k=8, seed=0)
    for ui in (ua, ub):
        ui.wait_idle()
        assert len(ui.annotate.keypoint.options) == 8
    # Back to back, without waiting: client a renames the even keypoints, b the odd ones,
    # each "select i, type a name, Rename" (b by Enter in the name field) interleaved.
    for n in range(8):
        wire, ui = (a, ua) if n % 2 == 0 else (b, ub)
        wire.update(ui.annotate.keypoint, f"{n}: kp{n:02d}")
        wire.update(ui.annotate.kp_name, f"name{n}")
        if wire is a:
            wire.update(ui.annotate.rename, True)
        else:
            wire.submit(ui.annotate.kp_form)
    deadline = time.time() + 60
    while time.time() < deadline and [k["name"] for k in app.studio.draft("mug")["keypoints"]] != \
            [f"name{n}" for n in range(8)]:
        time.sleep(0.05)
    ua.wait_idle()
    ub.wait_idle()
    names = [k["name"] for k in app.studio.draft("mug")["keypoints"]]
    right = sum(name == f"name{n}" for n, name in enumerate(names))
    assert right == 8, names
    # Each client kept its own selection: the last keypoint it picked.
    assert (ua.view.selected, ub.view.selected) == (6, 7)


def test_a_part_typed_in_the_browser_lands_on_the_selected_keypoint_and_shows_in_the_table(two_clients):
    app, (a, b), (ua, ub) = two_clients
    ua.view.sample(k=4, seed=0)
    ua.wait_idle()
    a.update(ua.annotate.keypoint, "1: kp01")
    a.update(ua.annotate.part, "rim")
    a.submit(ua.annotate.part_form)  # Enter
    a.update(ua.annotate.keypoint, "2: kp02")
    a.update(ua.annotate.part, "rim")
    a.update(ua.annotate.set_part, True)  # the button
    wait_for(lambda: [k.get("part") for k in app.studio.draft("mug")["keypoints"]] == [None, "rim", "rim", None],
             what="two keypoints in the rim part")
    ua.wait_idle()
    assert "| 1 | kp01 | rim |" in ua.annotate.table.content
    b.update(ub.annotate.keypoint, "1: kp01")
    wait_for(lambda: ub.view.selected == 1, what="b selects keypoint 1")
    ub.wait_idle()
    assert ub.annotate.part.value == "rim"  # the field follows the selection
    b.update(ub.annotate.part, "")
    b.submit(ub.annotate.part_form)
    wait_for(lambda: [k.get("part") for k in app.studio.draft("mug")["keypoints"]] == [None, None, "rim", None],
             what="b takes keypoint 1 out of the part")


def test_each_client_has_its_own_frame_and_a_moved_keypoint_is_followed(two_clients):
    app, (a, b), (ua, ub) = two_clients
    a.update(ua.scene.frame, 3)
    wait_for(lambda: ua.view.key.frame == 3, what="client a on frame 3")
    ua.wait_idle()
    assert ub.view.key.frame == 0  # b still shows frame 0
    assert ua.view.scene().key.frame == 3 and ub.view.scene().key.frame == 0
    # b annotates on its frame; a sees the edit in its table (templates are shared).
    ub.view.sample(k=5, seed=0)
    ub.wait_idle()
    b.update(ub.annotate.keypoint, "2: kp02")
    wait_for(lambda: ub.view.selected == 2, what="b selects keypoint 2")
    ua.wait_idle()
    assert "kp04" in ua.annotate.table.content
    # a moves keypoint 2 to the top: b's selection follows kp02 (now index 0), and b's Delete
    # deletes kp02, not what is at index 2 now.
    ua.view.reorder_keypoint(2, 0)
    ub.wait_idle()
    assert ub.view.selected == 0
    b.update(ub.annotate.kp_buttons, "Delete")
    wait_for(lambda: len(app.studio.draft("mug")["keypoints"]) == 4, what="the delete")
    assert [k["name"] for k in app.studio.draft("mug")["keypoints"]] == ["kp00", "kp01", "kp03", "kp04"]
    # One undo history for the session: three edits, three undos, then nothing to undo.
    assert [ua.view.undo() for _ in range(4)] == [True, True, True, False]
    assert len(app.studio.draft("mug")["keypoints"]) == 0


def test_a_save_the_disk_refuses_is_reported_and_the_server_goes_on(two_clients, monkeypatch):
    """A full disk while a browser renames a keypoint: that browser is told in one line (no
    traceback), session.json is unchanged, and the next rename, with room again, lands."""
    import errno
    import os

    app, (a, _), (ua, _) = two_clients
    ua.view.sample(k=4, seed=0)
    ua.wait_idle()
    session = app.studio.folder / "session.json"
    said = []
    monkeypatch.setattr(ua, "notify", lambda title, body, color="red": said.append((title, body)))

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    a.update(ua.annotate.keypoint, "1: kp01")
    wait_for(lambda: ua.view.selected == 1, what="keypoint 1 selected")
    ua.wait_idle()
    before = session.read_bytes()
    with monkeypatch.context() as disk:
        disk.setattr(os, "fsync", full)
        a.update(ua.annotate.kp_name, "full")
        a.update(ua.annotate.rename, True)
        wait_for(lambda: said, what="the error notification")
        ua.wait_idle()
    assert said == [("could not save", "No space left on device (free some disk space)")], said
    assert session.read_bytes() == before
    assert [k["name"] for k in app.studio.draft("mug")["keypoints"]] == ["kp00", "kp01", "kp02", "kp03"]
    a.update(ua.annotate.rename, True)  # the typed name is still there
    wait_for(lambda: app.studio.draft("mug")["keypoints"][1]["name"] == "full", what="the rename with room again")
    assert len(said) == 1


def test_add_view_mode_puts_a_click_on_the_selected_keypoint_and_selects_the_next(two_clients):
    app, (a, b), (ua, ub) = two_clients
    ua.view.sample(k=4, seed=0)
    ua.wait_idle()
    a.update(ua.scene.frame, 3)
    wait_for(lambda: ua.view.key.frame == 3, what="client a on frame 3")
    a.update(ua.scene.click_mode, "add view of keypoint")
    a.update(ua.annotate.keypoint, "1: kp01")
    wait_for(lambda: ua.view.selected == 1 and ua.scene.click_mode.value == "add view of keypoint",
             what="a in add-view mode with kp01 selected")
    ua.wait_idle()
    scene = ua.view.scene()
    target = scene.cloud.points[np.flatnonzero(ua.view.object_mask())[0]]
    eye = np.array([1.2, -0.4, 0.7], np.float32)
    ua.click(tuple(eye), tuple(target - eye))
    wait_for(lambda: len(app.studio.draft("mug")["keypoints"][1].get("views", [])) == 1, what="kp01's view")
    view = app.studio.draft("mug")["keypoints"][1]["views"][0]
    assert (view["dataset"], view["episode"], view["frame"]) == (ua.view.key.dataset, 0, 3)
    assert ua.view.selected == 2  # the next keypoint, to click through them
    ua.wait_idle()
    assert "| 1 | kp01 | - | 2 |" in ua.annotate.table.content and "| 0 | kp00 | - | 1 |" in ua.annotate.table.content
    # b, on frame 0, drops the view with the Edit group's button
    b.update(ub.annotate.keypoint, "1: kp01")
    wait_for(lambda: ub.view.selected == 1, what="b selects kp01")
    b.update(ub.annotate.kp_buttons, "Drop views")
    wait_for(lambda: "views" not in app.studio.draft("mug")["keypoints"][1], what="the views dropped")

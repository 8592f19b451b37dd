"""The studio's viser server: one :class:`~kdil_studio.studio.model.Studio` per session, one
:class:`~kdil_studio.studio.client.ClientUI` per browser.

No algorithm lives here: every button calls a :class:`Studio` method (which calls the
library). Each browser has its own view (frame, object, selected keypoint, colour mode:
its panels on ``client.gui``, its cloud on ``client.scene``, its events applied in order);
template edits, the undo history and the background jobs (the Train and Rollout tabs,
server-wide) are shared by all.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
import traceback
import warnings
from pathlib import Path
from typing import Any

from kdil_studio.errors import KdilError
from kdil_studio.session.store import open_or_create
from kdil_studio.studio.client import ClientUI
from kdil_studio.studio.jobs import JobManager
from kdil_studio.studio.model import Studio
from kdil_studio.studio.guard import check_options, guarded_server
from kdil_studio.studio.panels.jobs import JobPanels
from kdil_studio.studio.preflight import check_servable


class StudioServer:
    """A running studio: the viser server, the :class:`Studio` it serves, one :class:`ClientUI` per browser.

    Use :func:`serve`. ``studio`` is the shared state (tests assert on it); :meth:`clients`
    the browsers' views; ``url`` where to browse.
    """

    def __init__(self, studio: Studio, host: str = "127.0.0.1", port: int = 8080,
                 allow_origins: tuple[str, ...] = ()) -> None:
        self.studio = studio
        self.server = guarded_server(host, port, allow_origins, label=f"kdil-studio: {studio.data['name']}",
                                     verbose=False)
        self.host, self.port = host, self.server.get_port()
        self._clients: dict[int, ClientUI] = {}
        self._clients_lock = threading.Lock()
        self.server.scene.set_up_direction("+z")
        gui = self.server.gui
        gui.configure_theme(control_width="large")
        gui.main_panel.dock_right()  # beside the canvas, not over it
        tabs = gui.add_tab_group()
        self.tab_scene = tabs.add_tab("Scene")
        self.tab_annotate = tabs.add_tab("Annotate")
        self.tab_inspect = tabs.add_tab("Inspect")
        self.jobs = JobPanels(gui, tabs, JobManager(studio.folder), self._guard, studio)
        """The Train and Rollout tabs (background ``kdil-studio train`` / ``rollout`` jobs), shared by all browsers."""
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._stopped = threading.Event()
        self._poll = threading.Thread(target=self._poll_file, daemon=True, name="kdil-session-poll")
        self._poll.start()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def clients(self) -> list[ClientUI]:
        """The connected browsers' views, oldest first."""
        with self._clients_lock:
            return [self._clients[k] for k in sorted(self._clients)]

    def client_ui(self, client_id: int) -> ClientUI | None:
        with self._clients_lock:
            return self._clients.get(client_id)

    def notify(self, title: str, body: str, client: Any = None, color: str = "red") -> None:
        """A notification (not a traceback) in one browser, or in all when ``client`` is None."""
        clients = [client] if client is not None else list(self.server.get_clients().values())
        for c in clients:
            try:
                c.add_notification(title, body, auto_close_seconds=8.0, color=color)
            except Exception:  # a client that just left
                pass

    def _guard(self, fn: Any) -> Any:
        """Wrap a job-panel callback: KdilError -> red notification; any other error -> notification + stderr."""
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            client = getattr(args[0] if args else None, "client", None)
            try:
                return fn(*args, **kwargs)
            except KdilError as exc:
                self.notify("error", str(exc), client)
            except Exception as exc:  # a bug: say so without a traceback in the page
                traceback.print_exc(file=sys.stderr)
                self.notify("internal error", f"{type(exc).__name__}: {exc} (details in the server log)", client)
            return None
        return wrapper

    def headless(self) -> ClientUI:
        """A view drawn on the server-level GUI and scene (what every browser sees), for scripts and
        the benchmark that drive the studio without a browser."""
        with self._clients_lock:
            ui = ClientUI(self, _Headless(self.server))
            self._clients[-1] = ui
        ui.start()
        ui.wait_idle()
        return ui

    def _on_connect(self, client: Any) -> None:
        """A new browser: its own view and panels, drawn, its camera on the object (or where it last looked)."""
        with self._clients_lock:  # one browser's panels at a time (tab contexts are per thread)
            ui = ClientUI(self, client)
            self._clients[client.client_id] = ui
        ui.start()

    def _on_disconnect(self, client: Any) -> None:
        with self._clients_lock:
            ui = self._clients.pop(client.client_id, None)
        if ui is not None:
            ui.close()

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
        changed = self.studio.store.refresh()
        for ui in self.clients():
            ui.refresh(redraw=changed)

    def stop(self) -> None:
        """Stop serving (background jobs keep running; a new server finds them again)."""
        self._stopped.set()
        self.jobs.close()
        for ui in self.clients():
            ui.close()
        self.server.stop()


class _Headless:
    """Stands in for a viser client where no browser is: the server's own GUI and scene."""

    client_id = -1
    camera = None

    def __init__(self, server: Any) -> None:
        self.gui, self.scene = server.gui, server.scene

    def add_notification(self, title: str, body: str, **_: Any) -> None:
        print(f"kdil-studio: {title}: {body}", file=sys.stderr)


def serve(session: str, host: str = "127.0.0.1", port: int = 8080, root: Path = Path("sessions"),
          block: bool = True, extractor: Any = None, backend: dict[str, Any] | None = None,
          allow_origins: tuple[str, ...] = (), ray: Any = None) -> StudioServer:
    """Open or create ``root/<session>/session.json`` and serve the studio on ``host:port``.

    Binds 127.0.0.1 unless ``host`` says otherwise (then a warning: the studio has no
    authentication). With ``block`` it serves until interrupted; otherwise returns the
    running :class:`StudioServer` (stop it with ``.stop()``).

    Args:
        extractor: use this feature extractor instead of the session's backend (tests).
        backend: the backend a *new* session records (``{"name", "weights", "device"}``).
        allow_origins: origins besides the server's own whose pages may connect
            (:mod:`kdil_studio.studio.guard`).
        ray: "Match all" on Ray (a :class:`~kdil_studio.fanout.RaySpec`), or None.
    """
    if host not in ("127.0.0.1", "localhost", "::1"):
        warnings.warn(f"kdil-studio serves on {host}: anyone who can reach this address can edit the session",
                      stacklevel=2)
    check_options(host, port, allow_origins)  # before the session is opened or created
    store = open_or_create(session, Path(root), backend=backend)
    studio = Studio(store, extractor=extractor, ray=ray)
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

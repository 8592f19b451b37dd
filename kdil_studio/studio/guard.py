"""The studio's web surface: who may connect, on which port, and what a client may send.

:func:`guarded_server` makes the studio's ``viser.ViserServer`` and puts three defences on it:

1. **Origin and Host.** Every HTTP request and websocket handshake must name the bound
   address in ``Host`` (``localhost``, the address the client reached, or the bound host,
   with the bound port): a DNS-rebinding page (``Host: evil.example:8080``) gets 403. A
   request that carries ``Origin`` (a browser always does on a websocket) must come from
   that same address or from an origin the user allowed (``serve --allow-origin``): a page
   of another site opened in the user's browser cannot connect to the studio.
2. **The port asked for.** viser moves to the next port when one is busy; the studio
   refuses instead (unless port 0, any free port, was asked for).
3. **Only the studio's GUI events.** A client may set the ``value`` of a visible, enabled
   input the studio made, with a value of the input's kind (an option of a dropdown, a
   number inside a slider's range, a bounded text), click in the scene, drag the gizmo and submit a form (Enter);
   every other message (setting ``disabled`` or ``label`` of a handle, share-URL requests,
   uploads, commands, node drags) is dropped with one line on the server's stderr.

Hooked into viser 1.1's internals (``viser/infra/_infra.py``): viser calls
``websockets.asyncio.server.serve`` with its own ``process_request`` (the HTTP file
server) in its background thread while the constructor waits; while one studio server is
made, the ``websockets`` name in viser's infra module points to a view of the real package
whose ``serve`` wraps that ``process_request`` in the Host/Origin check. Incoming messages
are filtered by replacing ``_handle_incoming_message`` on the server's and every
connection's message handler (both are looked up per message).
"""

from __future__ import annotations

import dataclasses
import http
import math
import sys
import threading
from collections.abc import Callable
from typing import Any

from kdil_studio.errors import InputError

MAX_TEXT = 1000
"""Longest text a client may type into a text input, characters."""
MAX_ABS = 1e12
"""Largest magnitude of a number a client may send for an input without bounds."""
_LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")
_CREATE_LOCK = threading.Lock()


@dataclasses.dataclass(frozen=True)
class OriginPolicy:
    """Who may reach the studio over HTTP and websocket."""

    host: str
    """The address the server is bound to (``127.0.0.1`` by default)."""
    allow_origins: tuple[str, ...] = ()
    """Extra origins allowed in ``Origin`` (``scheme://host[:port]``, exact match)."""

    def allowed_hosts(self, local_ip: str, port: int) -> set[str]:
        """``Host`` header values naming this server when reached on ``local_ip:port``."""
        names = {*_LOOPBACK_NAMES, _bracket(self.host), _bracket(local_ip)}
        if self.host in ("0.0.0.0", "::", ""):
            names.discard(_bracket(self.host))
        return {f"{n}:{port}" for n in names}

    def refusal(self, headers: Any, local_ip: str, port: int) -> str | None:
        """Why a request with ``headers`` is refused, or None when it may go on."""
        hosts = self.allowed_hosts(local_ip, port)
        host = headers.get("Host")
        if host is None or host.lower() not in hosts:
            return f"Host {host!r} does not name this server"
        origin = headers.get("Origin")
        if origin is None:
            return None  # not sent by a browser page of another site (browsers always send it on a websocket)
        origin = origin.rstrip("/")
        if origin in self.allow_origins:
            return None
        if origin.lower() in {f"http://{h}" for h in hosts}:
            return None
        return f"Origin {origin[:80]!r} is not this server (serve --allow-origin ORIGIN allows one)"


def _bracket(ip: str) -> str:
    """An address as it appears in a ``Host`` header (IPv6 in brackets)."""
    return f"[{ip}]" if ":" in ip and not ip.startswith("[") else ip


def _log(line: str) -> None:
    print(f"kdil-studio: {line}", file=sys.stderr, flush=True)


def _guard_request(policy: OriginPolicy, process_request: Callable[..., Any] | None) -> Callable[..., Any]:
    """viser's ``process_request`` behind the Host/Origin check (403 on refusal)."""
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    def guarded(connection: Any, request: Any) -> Any:
        local_ip, port = connection.local_address[:2]
        why = policy.refusal(request.headers, local_ip, port)
        if why is not None:
            _log(f"refused {request.path[:80]!r}: {why}")
            body = f"refused: {why}\n".encode()
            return Response(http.HTTPStatus.FORBIDDEN, "Forbidden",
                            Headers({"Content-Type": "text/plain; charset=utf-8", "Content-Length": str(len(body))}),
                            body)
        return None if process_request is None else process_request(connection, request)

    return guarded


class _ModuleView:
    """Attribute access to a module with a few names replaced (viser's view of ``websockets``)."""

    def __init__(self, module: Any, overrides: dict[str, Any]) -> None:
        self._module, self._overrides = module, overrides

    def __getattr__(self, name: str) -> Any:
        if name in self._overrides:
            return self._overrides[name]
        return getattr(self._module, name)


def check_options(host: str, port: int, allow_origins: tuple[str, ...] = ()) -> OriginPolicy:
    """The policy of ``serve --host --port --allow-origin``, checked before anything is opened:
    every origin is ``scheme://host[:port]`` and ``port`` (unless 0) is free on ``host`` now.

    Raises:
        InputError: an origin is not one, or the port is in use.
    """
    import socket

    for origin in allow_origins:
        if not (origin.startswith(("http://", "https://")) and "/" not in origin.split("://", 1)[1].rstrip("/")
                and len(origin) <= 200 and origin.isprintable()):
            raise InputError(f"--allow-origin {origin[:80]!r} must be an origin like http://host:port (no path)")
    if port != 0:
        try:
            with socket.create_server((host, port), reuse_port=False):
                pass
        except OSError as exc:
            raise InputError(f"port {port} on {host} is in use ({exc.strerror}); stop what holds it, choose "
                             "another --port, or --port 0 for any free one") from None
    return OriginPolicy(host, tuple(o.rstrip("/") for o in allow_origins))


def guarded_server(host: str, port: int, allow_origins: tuple[str, ...] = (), **kwargs: Any) -> Any:
    """A started ``viser.ViserServer(host, port, **kwargs)`` with the module docstring's defences.

    Raises:
        InputError: ``port`` (not 0) is in use, or an ``allow_origins`` entry is not an origin.
    """
    import viser
    import websockets
    import websockets.asyncio.server as ws_server
    from viser.infra import _infra

    policy = check_options(host, port, allow_origins)

    def serve(*args: Any, process_request: Callable[..., Any] | None = None, **kw: Any) -> Any:
        return ws_server.serve(*args, process_request=_guard_request(policy, process_request), **kw)

    with _CREATE_LOCK:
        real = _infra.websockets
        _infra.websockets = _ModuleView(websockets, {"asyncio": _ModuleView(
            websockets.asyncio, {"server": _ModuleView(ws_server, {"serve": serve})})})
        try:
            server = viser.ViserServer(host=host, port=port, **kwargs)
        finally:
            _infra.websockets = real
    if port != 0 and server.get_port() != port:
        server.stop()
        raise InputError(f"port {port} on {host} is in use; stop what holds it, choose another --port, "
                         "or --port 0 for any free one")
    _filter_messages(server)
    return server


def _filter_messages(server: Any) -> None:
    """Let through only the client messages of the module docstring's item 3."""
    from viser import _messages as m

    allowed = {m.ScenePointerMessage, m.SceneNodeClickMessage, m.TransformControlsUpdateMessage,
               m.TransformControlsDragStartMessage, m.TransformControlsDragEndMessage,
               m.ViewerCameraMessage, m.GetRenderResponseMessage, m.LocalStorageGetItemResponseMessage,
               m.GuiFormSubmitMessage, m.GuiFormDirtyMessage}  # scene events, replies, Enter in a form
    # viser hands every client message to the server's handler and to the connection's: one rule for both

    def install(handler: Any, gui: Any) -> None:
        dispatch = handler._handle_incoming_message

        async def filtered(client_id: Any, message: Any) -> None:
            why = _refusal(message, gui, allowed)
            if why is None:
                await dispatch(client_id, message)
            else:
                _log(f"dropped a {type(message).__name__} from client {client_id}: {why}")

        handler._handle_incoming_message = filtered

    install(server._websock_server, server.gui)

    def on_connect(client: Any) -> None:
        install(client._websock_connection, client.gui)

    server.on_client_connect(on_connect)


def _refusal(message: Any, gui: Any, allowed: set[type]) -> str | None:
    """Why ``message`` is dropped, or None (a GUI update is checked against its handle)."""
    from viser import _messages as m

    if not isinstance(message, m.GuiUpdateMessage):
        return None if type(message) in allowed else "the studio defines no such event"
    handle = gui._gui_input_handle_from_uuid.get(message.uuid)
    if handle is None:
        return None  # not this scope's input (viser ignores it here; the scope that made it checks it)
    if set(message.updates) != {"value"}:
        return f"a client may set only an input's value, not {sorted(message.updates)[:3]}"
    state = handle._impl
    if state.removed or state.props.disabled or not state.props.visible:
        return "the input is removed, disabled or hidden"
    return _value_refusal(state, message.updates["value"])


def _value_refusal(state: Any, value: Any) -> str | None:
    """Why ``value`` is not a value of the input ``state`` (a viser ``_GuiHandleState``)."""
    from viser import _messages as m

    props = state.props

    def number(v: Any, lo: float | None = None, hi: float | None = None) -> bool:
        return (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v) <= MAX_ABS
                and (lo is None or v >= lo) and (hi is None or v <= hi))

    if isinstance(props, m.GuiButtonProps):
        ok = value is True
    elif isinstance(props, (m.GuiDropdownProps, m.GuiButtonGroupProps)):
        ok = isinstance(value, str) and value in props.options
    elif isinstance(props, m.GuiSliderProps):
        ok = number(value, props.min, props.max)
    elif isinstance(props, m.GuiNumberProps):
        ok = number(value, props.min, props.max)
    elif isinstance(props, m.GuiCheckboxProps):
        ok = isinstance(value, bool)
    elif isinstance(props, m.GuiTextProps):
        ok = isinstance(value, str) and len(value) <= MAX_TEXT and "\0" not in value
    elif isinstance(props, (m.GuiVector2Props, m.GuiVector3Props, m.GuiRgbProps, m.GuiRgbaProps,
                            m.GuiMultiSliderProps)):
        n = len(state.value)
        ok = isinstance(value, list) and len(value) == n and all(number(v) for v in value)
    else:
        return f"the studio takes no values for a {type(props).__name__}"
    return None if ok else f"{str(value)[:40]!r} is not a value of this {type(props).__name__[3:-5].lower()}"

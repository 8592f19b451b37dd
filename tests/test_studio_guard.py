"""The studio's web surface (kdil_studio/studio/guard.py): Host and Origin checks on HTTP and the
websocket, ``--allow-origin``, a busy port refused, and only the studio's GUI events accepted."""

from __future__ import annotations

import asyncio
import http.client
import socket

import pytest
import viser

from kdil_studio.errors import InputError
from kdil_studio.studio.guard import check_options, guarded_server


@pytest.fixture
def server():
    s = guarded_server("127.0.0.1", 0, ("http://tools.example:3000",), verbose=False)
    yield s
    s.stop()


def http_status(port: int, host: str, origin: str | None = None) -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", "/", headers={"Host": host, **({"Origin": origin} if origin else {})})
    status = conn.getresponse().status
    conn.close()
    return status


def ws_opens(port: int, origin: str | None) -> bool:
    import websockets.asyncio.client as client
    from websockets.exceptions import InvalidStatus

    async def attempt() -> bool:
        try:
            async with client.connect(f"ws://127.0.0.1:{port}", origin=origin,
                                      subprotocols=[f"viser-v{viser.__version__}"], open_timeout=10):
                return True
        except InvalidStatus as exc:
            assert exc.response.status_code == 403
            return False
    return asyncio.run(attempt())


def test_host_and_origin(server) -> None:
    port = server.get_port()
    assert http_status(port, f"127.0.0.1:{port}") == 200
    assert http_status(port, f"localhost:{port}") == 200
    assert http_status(port, f"evil.example:{port}") == 403  # DNS rebinding
    assert http_status(port, f"127.0.0.1:{port + 1}") == 403
    assert http_status(port, f"127.0.0.1:{port}", origin="http://evil.example") == 403
    assert http_status(port, f"127.0.0.1:{port}", origin=f"http://127.0.0.1:{port}") == 200
    assert ws_opens(port, f"http://127.0.0.1:{port}")
    assert ws_opens(port, f"http://localhost:{port}")
    assert ws_opens(port, "http://tools.example:3000")  # --allow-origin
    assert ws_opens(port, None)  # not a browser page (a local script can do anything anyway)
    assert not ws_opens(port, "http://127.0.0.1:9")  # another local page is another origin
    assert not ws_opens(port, "http://evil.example")
    assert not ws_opens(port, "null")  # a sandboxed frame or a file:// page


def test_a_busy_port_and_bad_origins_are_refused(server) -> None:
    with pytest.raises(InputError, match=f"port {server.get_port()} .* in use.*--port 0"):
        guarded_server("127.0.0.1", server.get_port(), verbose=False)
    with pytest.raises(InputError, match="must be an origin"):
        check_options("127.0.0.1", 0, ("evil",))
    with pytest.raises(InputError, match="must be an origin"):
        check_options("127.0.0.1", 0, ("http://a.example/path",))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(InputError, match="in use"):
            check_options("127.0.0.1", s.getsockname()[1])


def send(port: int, messages: list[dict]) -> None:
    """Connect as a browser of the studio's own origin would and send ``messages`` (msgpack, as
    viser's client does), then wait a moment for the server to act on them."""
    import msgspec
    import websockets.asyncio.client as client

    async def run() -> None:
        async with client.connect(f"ws://127.0.0.1:{port}", origin=f"http://127.0.0.1:{port}",
                                  subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
            for message in messages:
                await ws.send(msgspec.msgpack.encode(message))
            await asyncio.sleep(1.5)
    asyncio.run(run())


def update(handle, **updates) -> dict:
    return {"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": updates}


def test_only_the_studios_gui_events_are_accepted(server, capfd) -> None:
    button = server.gui.add_button("Export")
    dropdown = server.gui.add_dropdown("Mode", ("rgb", "pca"), initial_value="rgb")
    slider = server.gui.add_slider("Size", min=1.0, max=12.0, step=0.5, initial_value=4.0)
    text = server.gui.add_text("Name", initial_value="")
    hidden = server.gui.add_dropdown("Hidden", ("a", "b"), initial_value="a", visible=False)
    port = server.get_port()

    send(port, [update(button, disabled=True),  # the "one message disabled Export for every user"
                update(button, label="pwned", value=True),
                update(dropdown, value="../../etc"),
                update(slider, value=1e9),
                update(slider, value="4"),
                update(text, value="k" * 20_000),
                update(hidden, value="b"),
                {"type": "ShareUrlRequest"}])
    assert button.disabled is False and button.label == "Export"
    assert dropdown.value == "rgb" and slider.value == 4.0 and text.value == "" and hidden.value == "a"
    err = capfd.readouterr().err
    assert err.count("kdil-studio: dropped a ") == 8, err

    send(port, [update(dropdown, value="pca"), update(slider, value=6.5), update(text, value="rim")])
    assert dropdown.value == "pca" and slider.value == 6.5 and text.value == "rim"  # what the studio defines passes
    assert "dropped" not in capfd.readouterr().err


def test_serve_binds_the_loopback_address_by_default(tmp_path) -> None:
    import inspect

    from _hostile import build_world
    from kdil_studio.studio.app import serve

    assert inspect.signature(serve).parameters["host"].default == "127.0.0.1"
    app = serve("s", port=0, root=build_world(tmp_path) / "sessions", block=False)
    try:
        sockets = app.server._websock_server  # viser's bound address is the one it was given
        assert app.host == "127.0.0.1" and sockets._host == "127.0.0.1"
        assert http_status(app.port, f"127.0.0.1:{app.port}") == 200
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:  # this machine's outward address, if any
            try:
                probe.connect(("192.0.2.1", 9))
                outward = probe.getsockname()[0]
            except OSError:
                outward = None
        if outward and not outward.startswith("127."):
            with pytest.raises(OSError):
                socket.create_connection((outward, app.port), timeout=3).close()
    finally:
        app.stop()

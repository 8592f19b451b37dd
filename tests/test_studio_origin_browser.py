"""A page of another origin, opened in the user's browser, cannot drive the studio.

A live studio (``serve``) on one port; a second local HTTP server on another port serves a page
that opens a websocket to the studio, as viser's client does, and would send a GUI update. In
Debian chromium (playwright): that socket never opens (the handshake gets 403), the studio sees
no client, and ``session.json`` and the whole session folder are unchanged. The same script run
from the studio's own page connects (the check refuses the origin, not websockets).
"""

from __future__ import annotations

import functools
import http.server
import threading
import time
from pathlib import Path

import pytest
import viser

from _hostile import build_world, tree_digest
from kdil_studio.studio.app import serve
from test_studio_browser import ARGS, CHROMIUM, free_port, wait_for

PAGE = """<!doctype html><html><body><p id="state">pending</p><script>
const done = (what) => {{ if (!window.result) {{ window.result = what; document.getElementById("state").textContent = what; }} }};
const ws = new WebSocket("ws://127.0.0.1:{port}", ["viser-v{version}"]);
ws.onopen = () => {{ done("open"); ws.send(new Uint8Array([0x80])); }};
ws.onerror = () => done("error");
ws.onclose = (e) => done("closed " + e.code);
</script></body></html>"""

PROBE = """() => new Promise((resolve) => {{
  const ws = new WebSocket("ws://127.0.0.1:{port}", ["viser-v{version}"]);
  ws.onopen = () => {{ ws.close(); resolve("open"); }};
  ws.onerror = () => resolve("error");
}})"""


@pytest.fixture
def attacker(tmp_path: Path):
    """An HTTP server on another local port serving ``evil.html`` from ``tmp_path/site``."""
    site = tmp_path / "site"
    site.mkdir()
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield site, f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


def test_a_page_of_another_origin_cannot_connect(tmp_path: Path, attacker, capfd) -> None:
    from playwright.sync_api import sync_playwright

    world = build_world(tmp_path / "w")
    app = serve("s", port=free_port(), root=world / "sessions", block=False)
    site, origin = attacker
    (site / "evil.html").write_text(PAGE.format(port=app.port, version=viser.__version__))
    before = tree_digest(world / "sessions")
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = browser.new_page()
            page.set_default_timeout(90_000)
            page.goto(f"{origin}/evil.html")
            result = wait_for(lambda: page.evaluate("window.result || null"), timeout=60, what="the socket's fate")
            time.sleep(1.0)
            assert result != "open", result
            assert app.server.get_clients() == {}
            assert f"Origin '{origin}' is not this server" in capfd.readouterr().err

            page.goto(app.url)  # the control: the same socket from the studio's own page opens
            assert page.evaluate(PROBE.format(port=app.port, version=viser.__version__)) == "open"
            browser.close()
    finally:
        app.stop()
    assert tree_digest(world / "sessions") == before

"""A throw-away HTTP server on 127.0.0.1 for the remote-input tests (started and stopped by the
test; no range requests, like a plain web server), counting the GETs of every path."""

from __future__ import annotations

import collections
import functools
import http.server
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


class CountingHandler(http.server.SimpleHTTPRequestHandler):
    """Serves a folder; ``gets[path]`` counts the GET requests per URL path (clear it first)."""

    gets: collections.Counter[str] = collections.Counter()

    def do_GET(self) -> None:
        self.gets[self.path] += 1
        super().do_GET()

    def log_message(self, *args: object) -> None:
        pass


@contextmanager
def serve_folder(folder: Path) -> Iterator[str]:
    """``http://127.0.0.1:PORT`` serving ``folder`` until the block ends."""
    handler = functools.partial(CountingHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()

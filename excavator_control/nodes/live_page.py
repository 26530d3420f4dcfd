"""The live view's browser page: ``GET /`` serves live_page/index.html (plain HTML and
JavaScript, no network access), ``GET /events`` streams the frames as server-sent events
(``event: NAME``, ``data: JSON``).

Each page has a bounded queue; a page that falls behind loses its oldest frames (counted),
never holds up the publisher. The latest message of each latched event (the plan, the
status) is sent to a page when it connects.
"""
from __future__ import annotations

import json
import queue
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

PAGE = Path(__file__).resolve().parent / 'live_page' / 'index.html'
QUEUE = 64           # frames a page may lag behind before its oldest are dropped


class PageOut:
    """The page's HTTP server on ``host:port`` (in a daemon thread)."""

    def __init__(self, host: str, port: int) -> None:
        self.html = PAGE.read_bytes()
        self.clients: list[queue.Queue] = []
        self.latched: dict[str, bytes] = {}
        self.dropped = 0
        self.lock = threading.Lock()
        out = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:     # no line per request
                pass

            def do_GET(self) -> None:   # noqa: N802 - http.server's name
                if self.path.split('?')[0] in ('/', '/index.html'):
                    self.send_response(200)
                    self.send_header('Content-Type', 'text/html; charset=utf-8')
                    self.send_header('Content-Length', str(len(out.html)))
                    self.send_header('Cache-Control', 'no-store')
                    self.end_headers()
                    self.wfile.write(out.html)
                elif self.path.split('?')[0] == '/events':
                    out._stream(self)
                else:
                    self.send_error(404)

        class Server(ThreadingHTTPServer):
            daemon_threads = True
            allow_reuse_address = True

        self.httpd = Server((host, port), Handler)
        self.port = self.httpd.server_address[1]
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True,
                                       name='live-page')
        self.thread.start()

    @staticmethod
    def event(name: str, data: Any) -> bytes:
        return f'event: {name}\ndata: {json.dumps(data, allow_nan=False)}\n\n'.encode()

    def wanted(self) -> bool:
        return bool(self.clients)

    def publish(self, name: str, data: Any, latch: bool = False) -> None:
        chunk = self.event(name, data)
        with self.lock:
            if latch:
                self.latched[name] = chunk
            clients = list(self.clients)
        for q in clients:
            try:
                q.put_nowait(chunk)
            except queue.Full:
                try:
                    q.get_nowait()
                    self.dropped += 1
                    q.put_nowait(chunk)
                except (queue.Empty, queue.Full):
                    pass

    def _stream(self, h: BaseHTTPRequestHandler) -> None:
        q: queue.Queue = queue.Queue(QUEUE)
        h.send_response(200)
        h.send_header('Content-Type', 'text/event-stream')
        h.send_header('Cache-Control', 'no-store')
        h.end_headers()
        with self.lock:
            first = list(self.latched.values())
            self.clients.append(q)
        try:
            h.wfile.write(b'retry: 1000\n\n' + b''.join(first))
            h.wfile.flush()
            while True:
                try:
                    chunk = q.get(timeout=5.0)
                except queue.Empty:
                    chunk = b': keep-alive\n\n'
                h.wfile.write(chunk)
                h.wfile.flush()
        except (OSError, ValueError):
            pass            # the page went away
        finally:
            with self.lock:
                if q in self.clients:
                    self.clients.remove(q)

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()

"""A small OpenAI-compatible chat server that replays scripted answers over real HTTP.

`ScriptedServer(script)` binds 127.0.0.1 port 0 in a background thread. For each
POST to /v1/chat/completions it calls `script(request_json, n)` (n = 0-based call
count) which returns an `Action`. Received requests (headers and JSON bodies) are
kept in `.requests`; the peak number of requests in flight is `.max_in_flight`.
"""

from __future__ import annotations

import dataclasses
import http.server
import json
import threading
import time
from collections.abc import Callable


@dataclasses.dataclass
class Action:
    """What the server does: wait `delay` s, then answer `status` with `body`.

    `body` is a dict (sent as JSON) or bytes (sent as is, for malformed replies).
    """

    body: dict | bytes
    status: int = 200
    delay: float = 0.0


def completion(content: str | None, finish_reason: str = "stop", refusal: str | None = None,
               prompt_tokens: int = 11, completion_tokens: int = 7) -> dict:
    """A chat.completion body with one choice."""
    return {
        "id": "chatcmpl-test", "object": "chat.completion", "created": 0, "model": "scripted",
        "choices": [{"index": 0, "finish_reason": finish_reason,
                     "message": {"role": "assistant", "content": content, "refusal": refusal}}],
        "usage": {"prompt_tokens": prompt_tokens, "completion_tokens": completion_tokens,
                  "total_tokens": prompt_tokens + completion_tokens},
    }  # fmt: skip


def error(status: int, message: str = "scripted error") -> Action:
    return Action({"error": {"message": message, "type": "server_error", "code": status}}, status)


class ScriptedServer:
    def __init__(self, script: Callable[[dict, int], Action]):
        self.script = script
        self.requests: list[dict] = []
        self.in_flight = 0
        self.max_in_flight = 0
        self._lock = threading.Lock()
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # keep test output quiet
                pass

            def do_POST(self):
                n_bytes = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(n_bytes) or b"{}")
                with server._lock:
                    n = len(server.requests)
                    server.requests.append({"path": self.path, "headers": {k.lower(): v for k, v in self.headers.items()}, "json": body})
                    server.in_flight += 1
                    server.max_in_flight = max(server.max_in_flight, server.in_flight)
                try:
                    if self.path.rstrip("/") != "/v1/chat/completions":
                        action = error(404, f"no route {self.path}")
                    else:
                        action = server.script(body, n)
                    if action.delay:
                        time.sleep(action.delay)
                    payload = action.body if isinstance(action.body, bytes) else json.dumps(action.body).encode()
                    try:
                        self.send_response(action.status)
                        self.send_header("Content-Type", "application/json")
                        self.send_header("Content-Length", str(len(payload)))
                        self.end_headers()
                        self.wfile.write(payload)
                    except (BrokenPipeError, ConnectionResetError):
                        pass  # the client gave up (timeout test)
                finally:
                    with server._lock:
                        server.in_flight -= 1

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.base_url = f"http://127.0.0.1:{self.port}/v1"
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self) -> ScriptedServer:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()

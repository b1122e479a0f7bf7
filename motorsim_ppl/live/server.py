"""The live page's ASGI app (Starlette) and its server (uvicorn, bound to 127.0.0.1 only).

Routes: ``/`` the page, ``/live.js`` its script, ``/config`` the model's targets
and rule, ``/stats`` the open filters and step times, and the websocket ``/ws``.
Each websocket connection gets its own ``Session`` (one filter); closing the
connection frees it. The protocol, one JSON object per message:

* server -> page on connect: ``config`` (targets, labels, start, world bounds in metres, fps, rule);
* page -> server, each frame (25 fps): ``{"type": "frame", "z": [x, y], "sent": <ms>, "movement": <n>}``
  (``null`` coordinates are missing), or ``{"type": "reset"}`` to start a new movement;
* server -> page: ``posterior`` (``goal`` ``(K,)``, ``intention`` ``(J,)`` or null, ``decision``
  or null, ``step_ms``; ``sent`` and ``movement`` echoed, so the page measures end-to-end latency and
  drops replies to a movement it has reset), or
  ``error`` with a message (the filter keeps its state; a malformed frame changes nothing).

Steps run in a worker thread (``anyio.to_thread``) so that connections interleave
while torch computes (torch releases the GIL in its kernels): with 20 connections
the round trip is 2-5x shorter than stepping on the event loop (``benchmarks/live.py``).
"""
from __future__ import annotations

import itertools
import json
import statistics
from pathlib import Path

from ..errors import ModelError
from .session import LiveModel, Session

STATIC = Path(__file__).resolve().parent / "static"
HOST = "127.0.0.1"     # a person's own machine only: the page is never served to the network


def _imports():
    try:
        import anyio
        from starlette.applications import Starlette
        from starlette.responses import FileResponse, JSONResponse
        from starlette.routing import Route, WebSocketRoute
        from starlette.websockets import WebSocketDisconnect
    except ImportError:
        raise ModelError("motorsim live needs starlette and uvicorn: pip install 'motorsim-ppl[live]'") from None
    return anyio, Starlette, FileResponse, JSONResponse, Route, WebSocketRoute, WebSocketDisconnect


class Registry:
    """The open sessions (one per connection) and recent step times, for ``/stats`` and the leak test."""

    def __init__(self):
        self.sessions: dict = {}
        self.counter = itertools.count()
        self.step_ms: list = []
        self.served = 0
        self.errors = 0

    def open(self, model: LiveModel):
        key = next(self.counter)
        self.sessions[key] = Session(model)
        self.served += 1
        return key, self.sessions[key]

    def close(self, key) -> None:
        self.sessions.pop(key, None)

    def record(self, step_ms: float) -> None:
        self.step_ms.append(step_ms)
        del self.step_ms[:-5000]

    def stats(self) -> dict:
        times = sorted(self.step_ms)
        return {"sessions": len(self.sessions), "served": self.served, "errors": self.errors,
                "frames": len(times),
                "step_ms_median": statistics.median(times) if times else None,
                "step_ms_p95": times[int(0.95 * (len(times) - 1))] if times else None}


async def _handle(websocket, model, registry, anyio):
    """One connection: frames in, posteriors out, until the page closes it."""
    key, session = registry.open(model)
    try:
        await websocket.send_json(model.config())
        while True:
            text = await websocket.receive_text()
            reply = await anyio.to_thread.run_sync(_reply, session, text, registry)
            await websocket.send_text(json.dumps(reply, allow_nan=False))
    finally:
        registry.close(key)


def _reply(session: Session, text: str, registry: Registry) -> dict:
    try:
        message = json.loads(text)
        if not isinstance(message, dict) or message.get("type") not in ("frame", "reset"):
            raise ModelError('a message must be {"type": "frame", "z": [...]} or {"type": "reset"}')
        if message["type"] == "reset":
            session.reset()
            return {"type": "reset"}
        reply = session.step(message.get("z"))
    except (ModelError, ValueError) as error:    # json.JSONDecodeError is a ValueError
        registry.errors += 1
        return {"type": "error", "message": " ".join(str(error).split())}
    registry.record(reply["step_ms"])
    for key in ("sent", "movement"):   # echoed: the page's clock (latency) and which movement a reply is for
        value = message.get(key)
        reply[key] = value if isinstance(value, (int, float)) and not isinstance(value, bool) else None
    return reply


def create_app(model: LiveModel):
    """The Starlette app serving ``model``; ``app.state.registry`` holds the open filters."""
    anyio, Starlette, FileResponse, JSONResponse, Route, WebSocketRoute, WebSocketDisconnect = _imports()
    registry = Registry()

    async def page(request):
        return FileResponse(STATIC / "index.html", media_type="text/html")

    async def script(request):
        return FileResponse(STATIC / "live.js", media_type="application/javascript")

    async def config(request):
        return JSONResponse(model.config())

    async def stats(request):
        return JSONResponse(registry.stats())

    async def socket(websocket):
        await websocket.accept()
        try:
            await _handle(websocket, model, registry, anyio)
        except WebSocketDisconnect:
            pass

    app = Starlette(routes=[Route("/", page), Route("/live.js", script), Route("/config", config),
                            Route("/stats", stats), WebSocketRoute("/ws", socket)])
    app.state.registry = registry
    app.state.model = model
    return app


def make_server(model: LiveModel, port: int = 8765, log_level: str = "warning"):
    """A ``uvicorn.Server`` for ``model`` on ``127.0.0.1:port`` (not started)."""
    try:
        import uvicorn
    except ImportError:
        raise ModelError("motorsim live needs uvicorn: pip install 'motorsim-ppl[live]'") from None
    if not 0 <= int(port) <= 65535:
        raise ModelError(f"--port must be in 0..65535, got {port}")
    from uvicorn.config import WS_PROTOCOLS

    app = create_app(model)
    # The sans-I/O websockets protocol where this uvicorn has it (the legacy one is deprecated).
    protocol = "websockets-sansio" if "websockets-sansio" in WS_PROTOCOLS else "websockets"
    config = uvicorn.Config(app, host=HOST, port=int(port), log_level=log_level, ws=protocol, lifespan="off")
    server = uvicorn.Server(config)
    server.app = app
    return server

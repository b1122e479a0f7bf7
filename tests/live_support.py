"""Helpers for the live-page tests: a uvicorn server in a thread and human-like pointer paths."""
from __future__ import annotations

import contextlib
import socket
import threading
import time

import numpy as np

from motorsim_ppl.models import demonstrators


def free_port() -> int:
    with contextlib.closing(socket.socket()) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@contextlib.contextmanager
def running_server(model):
    """``(server, port)`` with the app serving ``model`` on 127.0.0.1 until the block ends."""
    from motorsim_ppl.live import make_server

    port = free_port()
    server = make_server(model, port=port)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("the live server did not start")
        time.sleep(0.02)
    try:
        yield server, port
    finally:
        server.should_exit = True
        thread.join(10)


def pointer_path(targets, goal, seed, frames=30):
    """A human-like (minimum-jerk, curved, tremulous) reach in metres, one row per 40 ms frame."""
    clip = demonstrators.human_reach(targets, goal, frames=frames, duration=0.95, onset=0.04, sigma_o=0.0,
                                     seed=seed)
    return np.asarray(clip.path)

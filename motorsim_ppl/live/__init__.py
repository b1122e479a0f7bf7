"""``motorsim live``: a local page where a person moves the mouse toward a target and watches recognition.

The page (``static/index.html``, ``static/live.js``) draws the targets on a
canvas; once the pointer rests on the start disc it sends the pointer's
position (metres) 25 times a second over a websocket. The server
(``server.py``, Starlette + uvicorn on 127.0.0.1) runs one filter per connection
on the online ``init`` / ``step`` API (``session.py``) and answers every frame
with the goal posterior (and the intention layer's, for a model with one) and
the decision, marked once the 0.7-for-5-frames rule fires.

>>> from motorsim_ppl.live import reaching_model, make_server   # doctest: +SKIP
>>> make_server(reaching_model(), port=8765).run()              # doctest: +SKIP
"""
from .server import HOST, create_app, make_server
from .session import LiveModel, Session, intentions_model, load_model, reaching_model, spec_model

__all__ = ["HOST", "LiveModel", "Session", "create_app", "intentions_model", "load_model", "make_server",
           "reaching_model", "spec_model"]

"""The console that ``serve`` runs: the runtime that owns the store, the session and the control
loop (``runtime``), the HTTP and WebSocket API (``api``), the viser view and experimenter panel
(``viewer``), viser on a private socket and its relay (``relay``), the Host, Origin, token and
content-type checks in front of all of it (``security``) and the process that starts them
(``server``).

The top of the flow: may import every package below it (``app.inputs``, ``app.experiment``,
``app.data``, ``robot``); nothing below imports it.
"""

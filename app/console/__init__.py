"""The console that ``serve`` runs: the runtime that owns the store, the session and the control
loop (``runtime``), the HTTP and WebSocket API (``api``), the viser view and experimenter panel
(``viewer``) and the process that starts them (``server``).

The top of the flow: may import every package below it (``app.inputs``, ``app.experiment``,
``app.data``, ``robot``); nothing below imports it.
"""

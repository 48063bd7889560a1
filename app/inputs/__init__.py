"""Pose sources: where the operator's hand comes from, converted to the world frame W at the
edge and handed to the session (``hand``: the API's stream and the viewer's gizmo, one at a
time). Trackers, replays and phones join here.

May import ``app.experiment``, ``app.data``, ``app.errors`` and ``robot``; the console uses it.
"""

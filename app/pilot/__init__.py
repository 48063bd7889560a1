"""Headless studies: whole protocols run with simulated participants on the simulated arm,
faster than real time (``simulate``, the ``wand-teleop simulate`` command).

Beside the console at the top of the flow: may import ``app.inputs``, ``app.experiment``,
``app.data`` and ``robot``.
"""

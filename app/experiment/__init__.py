"""The experiment core: frames and registration, the mappings, the layout and targets, the
protocol, the session, the simulated participant and the control loop.

Pure and clock-driven: every call takes the session time ``t``, so the same code runs in real
time under ``serve``, faster than real time under ``simulate`` and deterministically in tests.
May import ``app.data``, ``app.errors`` and ``robot``; nothing that serves or draws.
"""

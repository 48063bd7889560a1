"""Study design texts the tests share (``app.experiment.design``'s TOML).

:data:`MINIMAL` is a design of its own that differs from the paper's in every section, so a test
that reads a value back knows where it came from: one condition, ``Long wand`` (the wand
mapping, ``wand_length_m = 0.6``); three trials, feedback removed in the second; a position
tolerance of 3 cm; the target set ``few``, two poses relative to the hand's start (10 cm along
x; 10 cm along y turned 30 deg about z), each followed by a return to the start: 4 targets.
"""

from __future__ import annotations

MINIMAL = """
[study]
name = "mine"

[[conditions]]
label = "Long wand"
mapping = "wand"
params = { wand_length_m = 0.6 }

[trials]
per_condition = 3
without_feedback = [2]

[tolerances]
position_m = 0.03

[targets]
use = "few"

[targets.sets.few]
kind = "poses"
poses = [
    { offset_m = [0.1, 0.0, 0.0] },
    { offset_m = [0.0, 0.1, 0.0], rotation_deg = [0.0, 0.0, 30.0] },
]
"""

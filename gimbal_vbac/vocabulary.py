"""The project's named choices, each defined once and imported wherever it is used
(config schema, CLI flags, control socket, UI, simulator).
"""

from __future__ import annotations

# Control laws (docs/config.md control.law; gimbal_vbac.control.laws has one class each).
LAWS = ("proportional", "feedforward", "pid")
# Control modes (docs/modes.md).
MODES = ("hold", "centre", "slew", "dct", "follow")
# Per-axis setting of the follow mode (docs/modes.md, control.follow).
FOLLOW_AXES = ("hold", "follow")
# Built-in base motions of the simulator (or a CSV file; docs/simulator.md).
MOTION_PROFILES = ("still", "steps", "sine", "handheld")
# The adaptive gain's parameters (docs/config.md control.gain), in the order telemetry sends them.
GAIN_KEYS = ("lambda0", "lambda_inf", "slope")

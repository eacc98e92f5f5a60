"""Defaults of stage-1 (pseudo ground truth) training that the service's settings show.

Outside the ``worldmodel.pseudo_gt`` package on purpose: that package's ``__init__`` loads the networks and
torch, and ``service.settings`` (imported by every ``pwm`` command, most of which never train) needs only these
numbers.
"""

from __future__ import annotations

MODE_SCORE_STATES = 256  # pairs the prior modes are scored on after structure training

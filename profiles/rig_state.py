"""The rig's states, as its state machine, its shared memory, its status messages and its telemetry name them."""

from __future__ import annotations

from enum import IntEnum


class RigState(IntEnum):
    """The rig's state (after ros2_control's lifecycle): the value is what telemetry and shared memory carry."""

    SETUP = 0
    INIT = 1
    RUNNING = 2
    FAULT = 3
    TERMINATION = 4


RIG_STATES = tuple(state.name for state in RigState)
"""The state names, indexed by value: what a status message's `state` is one of."""

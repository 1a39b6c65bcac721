"""What each simulated flight mode does, per autopilot flavour.

The encodings (HEARTBEAT.custom_mode, DO_SET_MODE parameters) are the shared table
:mod:`mavguide.link.modes`; this module only says how the simulator flies each mode it knows.
Modes absent from a behaviour table are refused.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

from mavguide.link.modes import Flavour

__all__ = ["ARDU_ARMABLE", "ARDU_BEHAVIOUR", "PX4_BEHAVIOUR", "Behaviour", "behaviour_table", "mode_names"]

Behaviour = Literal["track", "hold", "zero", "takeoff", "land", "rtl"]
# "track": follow the companion's setpoints; "hold": hold the position captured on entry
# (sticks centred); "zero": zero velocity command (manual modes with centred sticks drift with
# the wind); the rest as named.
PX4_BEHAVIOUR: dict[str, Behaviour] = {
    "MANUAL": "zero", "STABILIZED": "zero", "ACRO": "zero", "ALTCTL": "zero", "POSCTL": "hold",
    "OFFBOARD": "track", "AUTO.LOITER": "hold", "AUTO.TAKEOFF": "takeoff", "AUTO.LAND": "land",
    "AUTO.RTL": "rtl",
}
ARDU_BEHAVIOUR: dict[str, Behaviour] = {
    "STABILIZE": "zero", "ALT_HOLD": "zero", "GUIDED": "track", "LOITER": "hold", "POSHOLD": "hold",
    "BRAKE": "hold", "LAND": "land", "RTL": "rtl",
}
#: ArduCopter modes that allow arming (Mode::allows_arming in ArduCopter/mode*.h)
ARDU_ARMABLE = frozenset({"STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "POSHOLD"})


def behaviour_table(flavour: Flavour) -> dict[str, Behaviour]:
    """Mode name -> behaviour of the modes the simulator flies for ``flavour``."""
    return PX4_BEHAVIOUR if flavour == "px4" else ARDU_BEHAVIOUR


def mode_names(flavour: Flavour) -> Sequence[str]:
    """Names of the modes the simulator can fly for ``flavour``."""
    return tuple(behaviour_table(flavour))

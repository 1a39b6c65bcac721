"""Flight-mode encodings of PX4 and ArduCopter in HEARTBEAT.custom_mode (one table, pure).

Used by the companion (:mod:`mavguide.link.companion`: which mode the vehicle is in, the
DO_SET_MODE it sends) and by the simulator (``mavguide_sim``: what it reports and accepts).

- PX4: ``union px4_custom_mode { uint16 reserved; uint8 main_mode; uint8 sub_mode; }``
  (``src/modules/commander/px4_custom_mode.h``): main mode in byte 2, sub mode (AUTO only)
  in byte 3.  DO_SET_MODE: param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = main mode,
  param3 = sub mode.
- ArduCopter: custom_mode is the mode number (``ArduCopter/mode.h``, ``enum class Number``);
  DO_SET_MODE param2 = that number.

>>> mode_name("px4", PX4_MODES["AUTO.LAND"]), mode_name("ardupilot", 4)
('AUTO.LAND', 'GUIDED')
>>> decode_set_mode("px4", 4, 3), decode_set_mode("ardupilot", 99)
('AUTO.LOITER', None)
"""

from __future__ import annotations

from typing import Literal

__all__ = [
    "ARDUCOPTER_GUIDED",
    "ARDUCOPTER_LAND",
    "ARDUCOPTER_MODES",
    "ARDUCOPTER_MODE_NUMBERS",
    "PX4_AUTO_SUB_MODES",
    "PX4_MAIN_AUTO",
    "PX4_MAIN_MODES",
    "PX4_MAIN_OFFBOARD",
    "PX4_MODES",
    "PX4_SUB_AUTO_LAND",
    "Flavour",
    "decode_set_mode",
    "is_guided_mode",
    "is_land_mode",
    "mode_name",
    "mode_table",
    "px4_custom_mode",
]

Flavour = Literal["px4", "ardupilot"]

#: PX4 main modes (px4_custom_mode.h, enum PX4_CUSTOM_MAIN_MODE)
PX4_MAIN_MODES: dict[int, str] = {
    1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED",
    8: "RATTITUDE",
}
#: PX4 AUTO sub modes (px4_custom_mode.h, enum PX4_CUSTOM_SUB_MODE_AUTO)
PX4_AUTO_SUB_MODES: dict[int, str] = {
    1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 7: "RTGS",
    8: "FOLLOW_TARGET", 9: "PRECLAND",
}
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_AUTO_LAND = 6

#: ArduCopter mode numbers (ArduCopter/mode.h, enum class Number)
ARDUCOPTER_MODE_NUMBERS: dict[int, str] = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD",
    17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD",
    23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL",
}
ARDUCOPTER_GUIDED = 4
ARDUCOPTER_LAND = 9


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 mode: main mode in byte 2, AUTO sub mode in byte 3.

    Parameters
    ----------
    main : int
        PX4 main mode (e.g. 6 = OFFBOARD, 4 = AUTO).
    sub : int, optional
        AUTO sub mode (e.g. 6 = LAND); 0 otherwise.

    Returns
    -------
    int
        ``main << 16 | sub << 24``.

    Examples
    --------
    >>> px4_custom_mode(6)
    393216
    """
    return (int(main) & 0xFF) << 16 | (int(sub) & 0xFF) << 24


#: PX4 mode name ("OFFBOARD", "AUTO.LOITER", ...) -> HEARTBEAT.custom_mode
PX4_MODES: dict[str, int] = {
    **{name: px4_custom_mode(main) for main, name in PX4_MAIN_MODES.items() if main != PX4_MAIN_AUTO},
    **{f"AUTO.{name}": px4_custom_mode(PX4_MAIN_AUTO, sub) for sub, name in PX4_AUTO_SUB_MODES.items()},
}
#: ArduCopter mode name -> HEARTBEAT.custom_mode (the mode number)
ARDUCOPTER_MODES: dict[str, int] = {name: num for num, name in ARDUCOPTER_MODE_NUMBERS.items()}


def mode_table(flavour: Flavour) -> dict[str, int]:
    """Mode name -> HEARTBEAT.custom_mode for one autopilot.

    Parameters
    ----------
    flavour : {"px4", "ardupilot"}
        Whose encoding.

    Returns
    -------
    dict of str to int
        PX4: "OFFBOARD", "POSCTL", "AUTO.LAND", …; ArduCopter: "GUIDED", "LOITER", …
    """
    return PX4_MODES if flavour == "px4" else ARDUCOPTER_MODES


def mode_name(flavour: Flavour, custom_mode: int) -> str:
    """Human-readable mode of HEARTBEAT.custom_mode.

    Parameters
    ----------
    flavour : {"px4", "ardupilot"}
        Whose encoding.
    custom_mode : int
        HEARTBEAT.custom_mode as the vehicle sends it.

    Returns
    -------
    str
        The mode's name; unknown values as ``MODE_n`` (ArduCopter) or ``MAIN_n`` / ``SUB_n`` (PX4).

    Examples
    --------
    >>> mode_name("px4", 6 << 16), mode_name("px4", (4 << 16) | (6 << 24)), mode_name("ardupilot", 99)
    ('OFFBOARD', 'AUTO.LAND', 'MODE_99')
    """
    cm = int(custom_mode)
    if flavour == "ardupilot":
        return ARDUCOPTER_MODE_NUMBERS.get(cm, f"MODE_{cm}")
    main, sub = (cm >> 16) & 0xFF, (cm >> 24) & 0xFF
    name = PX4_MAIN_MODES.get(main, f"MAIN_{main}")
    if main == PX4_MAIN_AUTO:
        name += "." + PX4_AUTO_SUB_MODES.get(sub, f"SUB_{sub}")
    return name


def decode_set_mode(flavour: Flavour, main: int, sub: int = 0) -> str | None:
    """The mode a MAV_CMD_DO_SET_MODE names.

    Parameters
    ----------
    flavour : {"px4", "ardupilot"}
        Whose encoding.
    main : int
        param2: the PX4 main mode, or the ArduCopter mode number.
    sub : int, optional
        param3: the PX4 AUTO sub mode.

    Returns
    -------
    str or None
        The mode's name, or None for an unknown mode.
    """
    if flavour == "ardupilot":
        return ARDUCOPTER_MODE_NUMBERS.get(int(main))
    if int(main) == PX4_MAIN_AUTO:
        sub_name = PX4_AUTO_SUB_MODES.get(int(sub))
        return None if sub_name is None else f"AUTO.{sub_name}"
    return PX4_MAIN_MODES.get(int(main))


def is_guided_mode(flavour: Flavour, custom_mode: int) -> bool:
    """True when the vehicle follows external setpoints: PX4 OFFBOARD or ArduCopter GUIDED.

    Parameters
    ----------
    flavour : {"px4", "ardupilot"}
        Whose encoding.
    custom_mode : int
        HEARTBEAT.custom_mode.
    """
    cm = int(custom_mode)
    if flavour == "ardupilot":
        return cm == ARDUCOPTER_GUIDED
    return ((cm >> 16) & 0xFF) == PX4_MAIN_OFFBOARD


def is_land_mode(flavour: Flavour, custom_mode: int) -> bool:
    """True for PX4 AUTO.LAND or ArduCopter LAND.

    Parameters
    ----------
    flavour : {"px4", "ardupilot"}
        Whose encoding.
    custom_mode : int
        HEARTBEAT.custom_mode.
    """
    cm = int(custom_mode)
    if flavour == "ardupilot":
        return cm == ARDUCOPTER_LAND
    return ((cm >> 16) & 0xFF) == PX4_MAIN_AUTO and ((cm >> 24) & 0xFF) == PX4_SUB_AUTO_LAND

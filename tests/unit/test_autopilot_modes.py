"""The shared mode table (mavguide.link.modes): the simulator and the companion agree on it."""

from __future__ import annotations

import pytest

from mavguide.link import modes
from mavguide.link.messages import Autopilot, decode_mode, is_guided_mode, is_land_mode
from mavguide_sim.modes import mode_names


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_every_simulated_mode_round_trips(flavour):
    table = modes.mode_table(flavour)
    ap = Autopilot(flavour)
    for name in mode_names(flavour):
        cm = table[name]
        assert modes.mode_name(flavour, cm) == name
        assert decode_mode(ap, cm) == name  # the companion reads what the simulator sends
        main, sub = (cm, 0) if flavour == "ardupilot" else ((cm >> 16) & 0xFF, (cm >> 24) & 0xFF)
        assert modes.decode_set_mode(flavour, main, sub) == name


def test_px4_encoding_bytes():
    # px4_custom_mode.h: main mode in byte 2, sub mode in byte 3
    assert modes.PX4_MODES["OFFBOARD"] == 6 << 16
    assert modes.PX4_MODES["AUTO.LAND"] == 4 << 16 | 6 << 24
    assert modes.decode_set_mode("px4", 4, 99) is None
    assert modes.decode_set_mode("px4", 6, 3) == "OFFBOARD"  # sub ignored outside AUTO
    assert is_land_mode(Autopilot.PX4, modes.PX4_MODES["AUTO.LAND"])
    assert not is_land_mode(Autopilot.PX4, modes.PX4_MODES["AUTO.LOITER"])


def test_guided_and_land_per_flavour():
    assert is_guided_mode(Autopilot.ARDUPILOT, modes.ARDUCOPTER_MODES["GUIDED"])
    assert not is_guided_mode(Autopilot.PX4, modes.ARDUCOPTER_MODES["GUIDED"])
    assert is_land_mode(Autopilot.ARDUPILOT, modes.ARDUCOPTER_MODES["LAND"])
    assert modes.mode_name("ardupilot", 12) == "MODE_12"
    assert modes.mode_name("px4", 9 << 16) == "MAIN_9"

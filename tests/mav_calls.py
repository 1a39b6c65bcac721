"""A ground station's calls, written once for both test clients (test helper).

:class:`MavCalls` is what a test does with a MAVLink client: wait for a message, collect a
stream, send a heartbeat, a command (and wait for its ACK), arm, switch modes, stream velocity
setpoints.  It needs three things of the class it is mixed into: ``send(msg)``, ``recv(timeout_s)``
(the messages of the next datagram, each with its arrival time, empty on timeout) and ``now()``
(the clock that ``recv`` waits on, s).  ``tests/integration/conftest.py`` ``MavClient`` has a real
UDP socket and the monotonic clock; ``tests/unit/virtual_sim.py`` ``VirtualClient`` the virtual
clock of a :class:`VirtualSim`, which its waits advance.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from mavguide.link.codec import mavlink2

Msg = Any

MASK_VELOCITY_YAW_RATE = 1479  # MAVSDK's velocity + yaw-rate type_mask
FRAME_LOCAL_NED = 1
FRAME_BODY_NED = 8


class MavCalls:
    """A ground station's calls over ``send`` / ``recv`` / ``now`` (see the module docstring)."""

    target_system: int = 1

    def send(self, msg: Msg) -> None:
        raise NotImplementedError

    def recv(self, timeout_s: float) -> list[tuple[float, Msg]]:
        raise NotImplementedError

    def now(self) -> float:
        raise NotImplementedError

    # ------------------------------------------------------------------ receiving

    def collect(self, duration_s: float, types: Iterable[str] | None = None) -> list[tuple[float, Msg]]:
        """Everything received for ``duration_s`` (optionally only ``types``), with arrival times."""
        want = set(types) if types is not None else None
        end = self.now() + duration_s
        out: list[tuple[float, Msg]] = []
        while (left := end - self.now()) > 0:
            out += [(t, m) for t, m in self.recv(left) if want is None or m.get_type() in want]
        return out

    def wait_for(
        self, mtype: str, pred: Callable[[Msg], bool] = lambda m: True, timeout_s: float = 3.0
    ) -> Msg:
        """The next message of ``mtype`` satisfying ``pred``; fails the test on timeout."""
        end = self.now() + timeout_s
        while (left := end - self.now()) > 0:
            for _, m in self.recv(left):
                if m.get_type() == mtype and pred(m):
                    return m
        raise AssertionError(f"no {mtype} matching within {timeout_s} s")

    def latest(self, mtype: str, duration_s: float = 0.3, component: int | None = None) -> Msg:
        """The last ``mtype`` received within ``duration_s`` (fails if none).

        ``component``: only from that source component (1: the autopilot itself).  The simulated
        autopilot routes heartbeats between its links as the real stacks do (``sim/routing.py``),
        so a probe also hears the companion's (component 191) heartbeat.
        """
        msgs = [(t, m) for t, m in self.collect(duration_s, [mtype])
                if component is None or m.get_srcComponent() == component]
        source = "" if component is None else f" from component {component}"
        assert msgs, f"no {mtype} in {duration_s} s{source}"
        return msgs[-1][1]

    # ------------------------------------------------------------------ sending

    def heartbeat(self) -> None:
        """Send our HEARTBEAT (a GCS: type GCS, autopilot INVALID)."""
        self.send(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE, 3
        ))

    def command_long(
        self, command: int, *params: float, target_component: int = 1, timeout_s: float = 2.0
    ) -> Msg:
        """Send COMMAND_LONG and return its COMMAND_ACK (fails the test if none arrives)."""
        p = [*map(float, params), *[0.0] * (7 - len(params))]
        self.send(mavlink2.MAVLink_command_long_message(self.target_system, target_component, command, 0, *p))
        return self.wait_for("COMMAND_ACK", lambda m: m.command == command, timeout_s)

    def arm(self, arm: bool = True) -> Msg:
        """MAV_CMD_COMPONENT_ARM_DISARM; returns the ACK."""
        return self.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    def set_mode_px4(self, main: int, sub: int = 0) -> Msg:
        """DO_SET_MODE with a PX4 custom main/sub mode; returns the ACK."""
        return self.command_long(mavlink2.MAV_CMD_DO_SET_MODE, 1.0, float(main), float(sub))

    def set_mode_ardupilot(self, number: int) -> Msg:
        """DO_SET_MODE with an ArduCopter mode number; returns the ACK."""
        return self.command_long(mavlink2.MAV_CMD_DO_SET_MODE, 1.0, float(number))

    def setpoint(
        self,
        vx: float = 0.0, vy: float = 0.0, vz: float = 0.0, yaw_rate: float = 0.0, *,
        frame: int = FRAME_BODY_NED, mask: int = MASK_VELOCITY_YAW_RATE, target_system: int | None = None,
    ) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED velocity setpoint (NED/FRD, m/s, rad/s)."""
        self.send(mavlink2.MAVLink_set_position_target_local_ned_message(
            0, self.target_system if target_system is None else target_system, 1, frame, mask,
            0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, yaw_rate,
        ))

    def stream_setpoints(
        self, duration_s: float, *args: float, rate_hz: float = 20.0, **kw: Any
    ) -> list[Msg]:
        """Stream a setpoint at ``rate_hz`` for ``duration_s``; returns what arrived meanwhile."""
        got: list[Msg] = []
        nxt = self.now()
        end = nxt + duration_s
        while (now := self.now()) < end:
            if now >= nxt:
                self.setpoint(*args, **kw)
                nxt += 1.0 / rate_hz
            got += [m for _, m in self.recv(min(nxt, end) - self.now())]
        return got

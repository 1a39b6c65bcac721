"""The whole simulated vehicle, pure: truth model + autopilot on a fixed-step clock.

:class:`Simulation` couples :class:`mavguide_sim.autopilot.Autopilot` with the truth model
(:class:`mavguide_sim.vehicle.TruthVehicle`).  It reads no clock and no socket: every call takes
``now`` (monotonic seconds); :mod:`mavguide_sim.server` moves bytes.
"""

from __future__ import annotations

import collections
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from mavguide.config import Config
from mavguide_sim.autopilot import Autopilot
from mavguide_sim.bandwidth import ARDUPILOT_TX_BUFFER_BYTES, PX4_TX_BUFFER_BYTES, SerialTx, frame_bytes_of
from mavguide_sim.estimator import Estimator
from mavguide_sim.mission import MissionStore
from mavguide_sim.telemetry import Outgoing
from mavguide_sim.vehicle import TruthVehicle

__all__ = ["Simulation", "TruthRow"]

log = logging.getLogger(__name__)

Msg = Any  # a pymavlink MAVLink_message


@dataclass(slots=True)
class TruthRow:
    """One row of the truth log: time (s since start), state x (8,), applied u (4,), wind (3,),
    mode, armed, and the autopilot estimator's position error (3,) ENU m (its belief minus the
    truth, origin offset and flagged resets excluded: the correlated error plus active glitches)."""

    t_s: float
    state: NDArray[np.float64]
    command: NDArray[np.float64]
    wind_enu_m_s: NDArray[np.float64]
    mode: str
    armed: bool
    est_error_enu_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))

    HEADER: ClassVar[tuple[str, ...]] = (
        "t_s", "x_m", "y_m", "z_m", "psi_rad", "u_m_s", "v_m_s", "w_m_s", "r_rad_s",
        "ux_m_s", "uy_m_s", "uz_m_s", "upsi_rad_s", "wind_x_m_s", "wind_y_m_s", "wind_z_m_s",
        "mode", "armed", "est_err_x_m", "est_err_y_m", "est_err_z_m",
    )

    def values(self) -> list[str | float | int]:
        """The CSV cells, in :attr:`HEADER` order (ENU/FLU, SI units)."""
        return [
            round(self.t_s, 6), *map(float, self.state), *map(float, self.command),
            *map(float, self.wind_enu_m_s), self.mode, int(self.armed), *map(float, self.est_error_enu_m),
        ]


class Simulation:
    """The whole simulated vehicle, pure: truth model + autopilot on a fixed-step clock.

    Parameters
    ----------
    cfg
        The configuration (``[sim]``, ``[truth]``, ``[model]`` are read).
    system_id
        MAVLink system id of the vehicle.
    now
        Monotonic start time (s).
    on_row
        Called with every :class:`TruthRow` (one per physics step) if given.

    Notes
    -----
    :meth:`advance` integrates in steps of exactly ``1 / physics_rate_hz`` until the simulation
    clock reaches ``now``, so the truth trajectory depends only on *which step* each message
    arrived before, never on wall-clock jitter of the steps themselves.

    The autopilot's controller runs once per step *boundary* (:meth:`_cycle`): it computes the
    command held over the following step from what had arrived by then, so a setpoint acts from
    the first boundary at or after its arrival, never before it (up to one step, ``dt_s``, after
    it).  That is what the real stacks do: PX4's ``MulticopterPositionControl::Run``
    (``src/modules/mc_pos_control/MulticopterPositionControl.cpp``) runs on each
    vehicle_local_position update and takes the newest trajectory_setpoint there
    (``_trajectory_setpoint_sub.update(&_setpoint)``), the one mavlink_receiver published on
    receipt; ArduCopter's ``handle_message_set_position_target_local_ned`` only stores the
    target (``mode_guided.set_velocity``), flown by ``ModeGuided::run`` at the next
    ``FAST_TASK(update_flight_mode)`` of the 400 Hz main loop (``ArduCopter/Copter.cpp``
    ``scheduler_tasks``).  :meth:`receive` first runs the boundaries that fell due before the
    message (a late scheduler must not let it act on a step already begun).
    """

    MAX_CATCH_UP_S = 0.5

    def __init__(
        self,
        cfg: Config,
        *,
        system_id: int = 1,
        now: float = 0.0,
        on_row: Callable[[TruthRow], None] | None = None,
    ) -> None:
        sim, truth = cfg.sim, cfg.truth
        x0 = np.asarray(truth.initial_state, dtype=float).copy()
        if sim.start_on_ground:
            x0[2] = 0.0
            x0[4:8] = 0.0
        self.cfg = sim
        self.system_id = system_id
        self.dt_s = 1.0 / sim.physics_rate_hz
        self.plant = truth.params(cfg.model)
        self.vehicle = TruthVehicle(
            self.plant, x0, gusts=truth.gusts, noise=truth.noise, seed=truth.seed,
            substeps=truth.substeps, ground=True, actuation_delay_s=truth.actuation_delay_s,
        )
        self._estimator_seed = sim.seed + 7919  # [sim] seed: the truth's noise stream is untouched
        self.estimator = Estimator(sim, x0[0:3], seed=self._estimator_seed)
        #: the stored mission, fence and rally plans: kept across a reboot (dataman / EEPROM)
        self.missions = MissionStore()
        self.autopilot = Autopilot(sim, system_id=system_id, state0=self.estimator.local(x0), now=now,
                                   ground_z_enu_m=self.estimator.ground_z_enu_m, plant=self.plant,
                                   missions=self.missions)
        #: ``sim.baud`` > 0: the serial line's transmit side (the vehicle's UART): every message
        #: leaves through it, in order, at baud / 10 bytes/s (:mod:`mavguide_sim.bandwidth`)
        self.tx: SerialTx | None = None
        if sim.baud > 0:
            self.tx = SerialTx(sim.baud, ARDUPILOT_TX_BUFFER_BYTES if sim.autopilot == "ardupilot"
                               else PX4_TX_BUFFER_BYTES)
        self.autopilot.tx = self.tx
        #: message type -> frames that did not fit the transmit buffer (not sent)
        self.tx_dropped: collections.Counter[str] = collections.Counter()
        self.t0 = float(now)
        self.steps = 0
        self.on_row = on_row
        self.u = np.zeros(4)
        self.skipped_s = 0.0
        #: boots so far (1 = the first); the server restarts the heartbeat sequence on a change
        self.boot_count = 1
        self._reboot_at_s = sim.reboot_at_s
        self._silent_until: float | None = None  # monotonic s, while rebooting
        # the controller cycle at the start boundary: the first step's command (held in self.u)
        self._outbox: list[Outgoing] = self._cycle(self.t0)

    @property
    def sim_time_s(self) -> float:
        """Simulated seconds since start (steps · dt)."""
        return self.steps * self.dt_s

    @property
    def rebooting(self) -> bool:
        """True while the autopilot reboots (no telemetry, every message dropped)."""
        return self._silent_until is not None

    def next_deadline(self) -> float:
        """Next time (monotonic s) :meth:`advance` has work: a physics step or a stream."""
        step = self.t0 + (self.steps + 1) * self.dt_s
        return step if self.rebooting else min(step, self.autopilot.next_due())

    def receive(self, msg: Msg, now: float) -> list[Outgoing]:
        """Hand one decoded message, arrived at ``now``, to the autopilot; returns its replies.

        The step boundaries up to ``now`` are run first (their broadcasts go out with the next
        :meth:`advance`), so the message acts from the first boundary after its arrival.
        """
        self._outbox += self._run_steps(now)
        if self.rebooting:
            return []
        return self._on_wire(self.autopilot.handle(msg, now), now)

    def _on_wire(self, out: list[Outgoing], now: float) -> list[Outgoing]:
        """With a serial line: each message through the transmit buffer at ``now``, delayed by its
        queue and its own bytes, or dropped when it does not fit; else unchanged."""
        tx = self.tx
        if tx is None or not out:
            return out
        sent = []
        for o in out:
            delay = tx.push(frame_bytes_of(o.msg), now)
            if delay is not None:
                sent.append(Outgoing(o.msg, o.to, delay))
            else:  # ArduPilot's streams wait for room (Autopilot.telemetry); the rest is lost here
                self.tx_dropped[o.msg.get_type()] += 1
        return sent

    def _reboot(self, t_step: float) -> None:
        """Start a reboot: motors stop (a vehicle in the air falls), everything goes silent."""
        self._reboot_at_s = None
        assert self.cfg.reboot_duration_s > 0
        self._silent_until = t_step + self.cfg.reboot_duration_s
        self.autopilot.armed = False
        log.warning("autopilot rebooting for %.1f s", self.cfg.reboot_duration_s)

    def _boot(self, t_step: float) -> None:
        """Finish a reboot: a fresh autopilot (modes, streams, time_boot_ms from 0; ArduPilot's SRn_*
        rates a REQUEST_DATA_STREAM saved survive, SET_MESSAGE_INTERVAL's do not) and a fresh EKF
        whose origin is where the vehicle is now (the boot point)."""
        self._silent_until = None
        x = self.vehicle.state
        self.estimator = Estimator(self.cfg, x[0:3], seed=self._estimator_seed + self.boot_count)
        self.estimator.events = []  # scripted events belong to the first boot
        self.estimator.yaw_resets = []  # and the new EKF's heading starts aligned
        self.estimator.heading_error_rad = 0.0
        ap = Autopilot(self.cfg, system_id=self.system_id, state0=self.estimator.local(x), now=t_step,
                       ground_z_enu_m=self.estimator.ground_z_enu_m, powered_up_in_air=True, plant=self.plant,
                       missions=self.missions, saved_sr_hz=self.autopilot.schedule.saved_sr_hz)
        ap._events = []  # the scripted pilot acted on the first boot only
        ap.tx = self.tx
        self.autopilot = ap
        self.boot_count += 1
        log.warning("autopilot booted (boot %d)", self.boot_count)

    def _cycle(self, t_b: float) -> list[Outgoing]:
        """The autopilot's cycle at the step boundary ``t_b`` (monotonic s, state at ``t_b``):
        reboot, estimator, timeouts and events, then the command held over the next step."""
        out: list[Outgoing] = []
        t_rel = self.sim_time_s
        if self._reboot_at_s is not None and t_rel >= self._reboot_at_s:
            self._reboot(t_b)
        if self._silent_until is not None and t_b >= self._silent_until:
            self._boot(t_b)
        est, ap = self.estimator, self.autopilot
        if not self.rebooting:
            for kind, delta in est.update(t_rel):
                log.info("estimator %s by %s m (ENU)", kind, np.round(delta, 3).tolist())
                if kind == "reset":
                    ap.on_estimator_reset(delta)
                elif kind == "yaw":
                    ap.on_heading_reset(float(delta[0]))
            ap.ground_z_enu_m = est.ground_z_enu_m
            ap.wind_enu_m_s = self.vehicle.wind()  # in the EKF's ground velocity (ArduCopter's velocity loop)
            ap.ekf_healthy = est.healthy
            ap.reset_counter = est.reset_counter
        x = est.local(self.vehicle.state)
        if self.rebooting:
            ap._x = x
            self.u = ap.command(t_b, x)  # disarmed: on the ground nothing, in the air a fall
        else:
            out += ap.update(t_b, x)
            self.u = ap.command(t_b, x)
        if est.heading_error_rad != 0.0:
            # the autopilot's command is in the heading frame it believes; its velocity loops close
            # on the GPS-aided NED velocity, so the world velocity is R(ψ_est)·u: in the true
            # heading frame that is u rotated by the heading error
            c, sn = math.cos(est.heading_error_rad), math.sin(est.heading_error_rad)
            ux, uy = float(self.u[0]), float(self.u[1])
            self.u = np.array([c * ux - sn * uy, sn * ux + c * uy, self.u[2], self.u[3]])
        return out

    def _step(self, t_step: float) -> list[Outgoing]:
        """One physics step ending at ``t_step`` under the command of its start boundary, then
        the cycle at ``t_step``; the row has the state and estimator error at ``t_step`` and the
        command (with its mode and arming) that acted over the step."""
        u, mode, armed = self.u.copy(), self.autopilot.mode, self.autopilot.armed
        self.vehicle.step(u, self.dt_s)
        self.steps += 1
        out = self._cycle(t_step)
        if self.on_row is not None:
            self.on_row(TruthRow(self.sim_time_s, self.vehicle.state, u, self.vehicle.wind(), mode, armed,
                                 self.estimator.error_enu_m))
        return out

    def _run_steps(self, now: float) -> list[Outgoing]:
        """Integrate every step that ends by ``now`` (skipping ahead after a stall)."""
        out: list[Outgoing] = []
        behind = now - (self.t0 + self.steps * self.dt_s)
        if behind > self.MAX_CATCH_UP_S:  # stalled (debugger, suspend): do not fast-forward
            skip = int((behind - self.dt_s) / self.dt_s)
            self.t0 += skip * self.dt_s
            self.skipped_s += skip * self.dt_s
            log.warning("simulation fell %.2f s behind real time; skipped ahead", behind)
        while self.t0 + (self.steps + 1) * self.dt_s <= now:
            out += self._step(self.t0 + (self.steps + 1) * self.dt_s)
        return out

    def advance(self, now: float) -> list[Outgoing]:
        """Integrate up to ``now`` in fixed steps, then emit the telemetry that is due."""
        out, self._outbox = self._outbox, []
        out = self._on_wire(out + self._run_steps(now), now)  # on the line before the streams
        ap = self.autopilot
        if not self.rebooting and ap.next_due() <= now:
            est = self.estimator
            out += self._on_wire(ap.telemetry(now, est.local(self.vehicle.measure()),
                                              est.local(self.vehicle.state)), now)
        return out

"""The parameter protocol of the companion's component (191): tune the NMPC from a ground station.

Pure, sans-I/O (``now`` and the reference time are passed in); the loop routes the messages
addressed to our component here and sends what comes back.  Reference: the MAVLink parameter
microservice (https://mavlink.io/en/services/parameter.html) and common.xml's PARAM_* messages.

- PARAM_REQUEST_LIST: every parameter as PARAM_VALUE with ``param_count`` = the table's length
  and ``param_index`` = its row, queued and sent at :data:`SEND_RATE_HZ` whatever the tick rate
  (:meth:`ParamServer.poll`), as ArduPilot's ``GCS_MAVLINK::queued_param_send`` paces them by
  time on a radio link.
- PARAM_REQUEST_READ: by ``param_index``, or by ``param_id`` when the index is −1; an unknown
  one is ignored (the protocol before PARAM_ERROR; MAVProxy and QGroundControl time out).
- PARAM_SET: validated with the configuration's own range of the key (and its cross-key rules);
  accepted, the new value is echoed in a PARAM_VALUE and applies from the next tick
  (:meth:`GuidanceLoop.set_params`: a run-time parameter of the built problem, nothing is
  rebuilt); refused, the PARAM_VALUE echoes the old value (the spec: "respond with the current
  value") and a STATUSTEXT names the allowed range.  Either way the exchange is in the tlog (the
  daemon records every frame both ways) and a STATUSTEXT says what changed.
- Values live in memory only: the spec's PARAM_SET "writes to permanent storage", but a value
  tuned in flight must not become the next flight's configuration by itself.  They are written
  to a file only when asked: MG_SAVE = 1 (echoed as 1, so a ground station sees its set taken,
  then 0 once the file is written), or MAV_CMD_PREFLIGHT_STORAGE (245) with param1 = 1
  addressed to component 191; the file is a TOML overlay of the changed keys
  (:meth:`ParamServer.save_text`) to merge into the config.
- Types: REAL32 for every float key; INT32 for MG_SAVE.  An INT32 value is sent C-cast (the
  float 1.0), the encoding of a component that is not PX4's autopilot: MAVProxy decodes bytewise
  only what comes from a component whose own HEARTBEAT says PX4 (``mavproxy_param.py``
  ``handle_px4_param_value``, per system *and* component), and ours says MAV_AUTOPILOT_INVALID.
  A set is accepted in either encoding: an INT32 that is not a whole float is read bytewise (a
  ground station that encodes every INT32 of a PX4 system bytewise sends 1 as 1.4e-45).

The table (:func:`param_table`, generated for the docs by :func:`markdown_table`): names of at
most 16 characters mapped from config keys, one row per weight of Q, R, R_Δ, the path speed v_t
and λ, k of each obstacle the problem contains (``obstacles[j]`` with weight > 0; MG_OB<j+1>_…).
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from mavguide.config import Config, ControllerConfig, ObstacleConfig, ReferenceConfig, range_text
from mavguide.control.runtime import RuntimeParams
from mavguide.link.codec import mavlink2

__all__ = ["COMPONENT_ID", "ParamEvent", "ParamServer", "ParamSpec", "markdown_table", "param_table"]

COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
NAME_LEN = 16
REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
INT32 = mavlink2.MAV_PARAM_TYPE_INT32
#: a run-time speed change may not exceed this multiple of the configured v_t (the path is checked
#: against Assumption 3.1 for it at start: see :class:`ParamServer`)
SPEED_FACTOR_MAX = 2.0
#: PARAM_VALUEs of a list request sent per second, whatever the control rate (10 per tick was
#: 100/s at 10 Hz but 500/s at 50 Hz: the whole list in one burst on a radio link) ...
SEND_RATE_HZ = 100.0
#: ... and at most this many at once (the first poll, and after a pause)
SEND_BURST = 10

_STATE = (("X", "x (ENU east position)"), ("Y", "y (north position)"), ("Z", "z (height)"),
          ("YAW", "ψ (yaw)"), ("U", "u (forward speed)"), ("V", "v (lateral speed)"),
          ("W", "w (climb rate)"), ("R", "r (yaw rate)"))
_INPUT = (("X", "u_x (forward command)"), ("Y", "u_y (lateral command)"), ("Z", "u_z (climb command)"),
          ("YAW", "u_ψ (yaw-rate command)"))


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One parameter: MAVLink ``name`` (≤ 16 characters), the config ``key`` it maps to, type,
    meaning and the range (``bounds``: the config field's gt/ge/lt/le)."""

    name: str
    key: str
    kind: Literal["REAL32", "INT32"]
    doc: str
    bounds: dict[str, float] = field(default_factory=dict)

    @property
    def range(self) -> str:
        """The allowed range as text ("> 0 and <= 1e+07")."""
        return range_text(self.bounds) or "any"


def _md(cls: type, name: str) -> tuple[dict[str, float], str]:
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    md = {k: float(v) for k, v in f.metadata.items() if k in ("gt", "ge", "lt", "le")}
    return md, str(f.metadata.get("doc", ""))


def param_table(cfg: Config, speed_factor_max: float = SPEED_FACTOR_MAX,
                n_obstacles: int | None = None) -> tuple[ParamSpec, ...]:
    """The companion's parameters for configuration ``cfg`` (order = ``param_index``); in flight
    v_t may be set up to ``speed_factor_max`` times the configured one; λ and k of the first
    ``n_obstacles`` obstacles (default all; a mission's fence obstacles are not tunable)."""
    rows: list[ParamSpec] = []
    for key, short, what, names in (("q_diag", "Q", "Q weight of", _STATE),
                                    ("r_diag", "R", "R weight of", _INPUT),
                                    ("r_rate_diag", "RD", "R_Δ weight (0 = off) of", _INPUT)):
        md, _doc = _md(ControllerConfig, key)
        for i, (n, meaning) in enumerate(names):
            rows.append(ParamSpec(f"MG_{short}_{n}", f"controller.{key}[{i}]", "REAL32",
                                  f"{what} {meaning}", md))
    md, doc = _md(ReferenceConfig, "speed")
    md = {**md, "le": min(md.get("le", math.inf), speed_factor_max * cfg.reference.speed)}
    rows.append(ParamSpec("MG_SPEED", "reference.speed", "REAL32",
                          f"{doc}; in flight at most {SPEED_FACTOR_MAX:g}x the configured value (1x when "
                          "the path is not checked for it), θ stays continuous", md))
    md_w, doc_w = _md(ObstacleConfig, "weight")
    md_k, doc_k = _md(ObstacleConfig, "sharpness")
    for j, ob in enumerate(cfg.obstacles[: n_obstacles]):
        if ob.weight <= 0.0:
            continue  # not in the problem (configured λ = 0): nothing to tune in flight
        rows.append(ParamSpec(f"MG_OB{j + 1}_LAM", f"obstacles[{j}].weight", "REAL32",
                              f"obstacle {j + 1}: {doc_w} (0 = ignore it)", md_w))
        rows.append(ParamSpec(f"MG_OB{j + 1}_K", f"obstacles[{j}].sharpness", "REAL32",
                              f"obstacle {j + 1}: {doc_k} (1/m²; k·r_s² <= 700)", md_k))
    rows.append(ParamSpec("MG_SAVE", "-", "INT32",
                          "set to 1: write the changed values to the parameter file (reads 0)",
                          {"ge": 0.0, "le": 1.0}))
    for r in rows:
        assert len(r.name) <= NAME_LEN, r.name
    return tuple(rows)


def markdown_table(cfg: Config | None = None) -> str:
    """The docs' parameter table (``python -m mavguide.link.params``), for ``cfg`` (default: one
    configured obstacle, to show the per-obstacle rows)."""
    if cfg is None:
        cfg = dataclasses.replace(Config(), obstacles=(ObstacleConfig(center_m=(0.0, 0.0, 0.0)),))
    lines = ["| parameter | type | config key | meaning | range |", "|---|---|---|---|---|"]
    for r in param_table(cfg):
        rng = "> 0 and <= min(100, 2 × reference.speed)" if r.name == "MG_SPEED" else r.range
        lines.append(f"| `{r.name}` | {r.kind} | `{r.key}` | {r.doc} | {rng} |")
    return "\n".join(lines)


class ParamRefused(ValueError):
    """A PARAM_SET that is not applied; the message names the parameter and the allowed range."""


def current_value(spec: ParamSpec, rp: RuntimeParams) -> float:
    """The value of ``spec`` in ``rp`` (MG_SAVE reads 0)."""
    key = spec.key
    if key == "-":
        return 0.0
    if key == "reference.speed":
        return rp.speed
    if key.startswith("controller."):
        name, idx = key[len("controller."):].rstrip("]").split("[")
        return float(getattr(rp, name)[int(idx)])
    j = int(key[len("obstacles["): key.index("]")])
    return float((rp.obstacle_weight if key.endswith(".weight") else rp.obstacle_sharpness)[j])


def _f32(v: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", v))[0]) if math.isfinite(v) and abs(v) < 3e38 else v


def _check(spec: ParamSpec, value: float) -> float:
    """``value`` checked against the range; a value that equals an inclusive bound in float32 (the
    wire's precision: 0.6 arrives as 0.6000000238) is taken as that bound.  Returns the value."""
    b = spec.bounds
    for k in ("le", "ge"):
        if k in b and value != b[k] and _f32(value) == _f32(b[k]):
            value = b[k]
    ok = math.isfinite(value)
    ok = ok and ("gt" not in b or value > b["gt"]) and ("ge" not in b or value >= b["ge"])
    ok = ok and ("lt" not in b or value < b["lt"]) and ("le" not in b or value <= b["le"])
    if not ok:
        raise ParamRefused(f"{spec.name} {value:g} refused: allowed {spec.range} ({spec.key})")
    return value


def apply_value(spec: ParamSpec, value: float, rp: RuntimeParams, cfg: Config,
                t_ref_s: float) -> RuntimeParams:
    """``rp`` with ``spec`` set to ``value``, checked against the key's range and the config's
    cross-key rules; raises :class:`ParamRefused`.  A speed change keeps θ continuous at the
    reference time ``t_ref_s`` (NaN before the engage)."""
    value = _check(spec, value)
    key = spec.key
    if key == "reference.speed":
        return rp.with_speed(value, t_ref_s)
    if key.startswith("controller."):
        name, idx = key[len("controller."):].rstrip("]").split("[")
        vals = list(getattr(rp, name))
        vals[int(idx)] = float(value)
        changes: dict[str, Any] = {name: tuple(vals)}
        return dataclasses.replace(rp, **changes)
    j = int(key[len("obstacles["): key.index("]")])
    if key.endswith(".weight"):
        w = list(rp.obstacle_weight)
        w[j] = float(value)
        return dataclasses.replace(rp, obstacle_weight=tuple(w))
    kr2 = value * cfg.obstacles[j].safe_radius_m ** 2
    if kr2 > 700.0:  # config._check_cross: the sigmoid's argument
        raise ParamRefused(f"{spec.name} {value:g} refused: k·r_s² = {kr2:g} > 700 ({key})")
    k = list(rp.obstacle_sharpness)
    k[j] = float(value)
    return dataclasses.replace(rp, obstacle_sharpness=tuple(k))


@dataclass(slots=True)
class ParamEvent:
    """What one message did: messages to send now, new parameter values to apply between ticks
    (None: unchanged), STATUSTEXT lines (severity, text), and whether a save was asked for."""

    messages: list[Any] = field(default_factory=list)
    params: RuntimeParams | None = None
    texts: list[tuple[int, str]] = field(default_factory=list)
    save: bool = False
    command_ack: tuple[int, int] | None = None  # (command, result) when a command asked for the save


class ParamServer:
    """The parameter protocol of one component (see the module docstring).

    Parameters
    ----------
    cfg
        The configuration: the table, the ranges and the configured values.
    component_id
        Our component (191, ONBOARD_COMPUTER).
    speed_factor_max
        MG_SPEED's upper limit as a multiple of the configured v_t (the loop passes 1 when the path
        fails Assumption 3.1 over twice its configured θ range).
    """

    def __init__(self, cfg: Config, *, component_id: int = COMPONENT_ID,
                 speed_factor_max: float = SPEED_FACTOR_MAX, n_obstacles: int | None = None) -> None:
        self.cfg = cfg
        self.component_id = component_id
        self.speed_factor_max = speed_factor_max
        self.n_obstacles = len(cfg.obstacles) if n_obstacles is None else n_obstacles
        self.table = param_table(cfg, speed_factor_max, n_obstacles)
        self._by_name = {r.name: i for i, r in enumerate(self.table)}
        self._queue: deque[int] = deque()
        self._credit = 0.0               # PARAM_VALUEs due (SEND_RATE_HZ since _credit_t, ≤ SEND_BURST)
        self._credit_t = math.nan        # the clock of the last poll (s)
        self.configured = RuntimeParams.from_config(cfg)
        self.sets = 0
        self.refused = 0

    # ------------------------------------------------------------------ encoding

    def for_us(self, msg: Any, system_id: int) -> bool:
        """Whether a PARAM_* request is addressed to us (our system or all, our component or all)."""
        return (int(msg.target_system) in (0, system_id)
                and int(msg.target_component) in (0, self.component_id))

    def _encode(self, spec: ParamSpec, value: float) -> float:
        return float(value) if spec.kind == "REAL32" else float(round(value))  # C cast

    def _decode(self, spec: ParamSpec, msg: Any) -> float:
        v = float(msg.param_value)
        if spec.kind == "REAL32" or not math.isfinite(v) or v == round(v):
            return v
        return float(struct.unpack("<i", struct.pack("<f", v))[0])  # sent bytewise

    def value_message(self, index: int, rp: RuntimeParams, override: float | None = None) -> Any:
        """PARAM_VALUE of row ``index`` with its current value in ``rp`` (or ``override``)."""
        spec = self.table[index]
        value = current_value(spec, rp) if override is None else override
        return mavlink2.MAVLink_param_value_message(
            spec.name.encode(), self._encode(spec, value),
            REAL32 if spec.kind == "REAL32" else INT32, len(self.table), index)

    # ------------------------------------------------------------------ protocol

    def handle(self, msg: Any, rp: RuntimeParams, t_ref_s: float, now_s: float = math.nan) -> ParamEvent:
        """One PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET addressed to us, with the
        current values ``rp``, the reference time ``t_ref_s`` (s; NaN before the engage) and the
        loop's clock ``now_s`` (s: a list request's pacing starts there)."""
        ev = ParamEvent()
        mtype = msg.get_type()
        if mtype == "PARAM_REQUEST_LIST":
            self._queue = deque(range(len(self.table)))
            self._credit, self._credit_t = float(SEND_BURST), math.nan
            ev.messages = self.poll(rp, now_s)
        elif mtype == "PARAM_REQUEST_READ":
            idx = int(msg.param_index)
            i = self._index(msg.param_id) if idx < 0 else (idx if idx < len(self.table) else None)
            if i is not None:
                ev.messages = [self.value_message(i, rp)]
        elif mtype == "PARAM_SET":
            self._set(msg, rp, t_ref_s, ev)
        return ev

    def poll(self, rp: RuntimeParams, now_s: float) -> list[Any]:
        """The PARAM_VALUEs of a list request due at ``now_s`` (s, the loop's clock; call every
        tick): :data:`SEND_RATE_HZ` a second since the last poll, at most :data:`SEND_BURST` at once."""
        if not self._queue:
            return []
        if math.isfinite(self._credit_t) and now_s > self._credit_t:
            self._credit = min(float(SEND_BURST), self._credit + (now_s - self._credit_t) * SEND_RATE_HZ)
        if math.isfinite(now_s):
            self._credit_t = now_s
        n = min(len(self._queue), int(self._credit + 1e-9))  # 0.1 s at 100/s: 10, not 9.999…
        self._credit -= n
        return [self.value_message(self._queue.popleft(), rp) for _ in range(n)]

    def index(self, name: str) -> int:
        """The row of parameter ``name`` (KeyError if there is none)."""
        return self._by_name[name]

    def _index(self, param_id: Any) -> int | None:
        name = param_id.decode(errors="replace") if isinstance(param_id, bytes) else str(param_id)
        return self._by_name.get(name.rstrip("\x00").strip().upper())

    def _set(self, msg: Any, rp: RuntimeParams, t_ref_s: float, ev: ParamEvent) -> None:
        i = self._index(msg.param_id)
        if i is None:
            return  # unknown: ignored (no PARAM_VALUE can be sent for it)
        spec = self.table[i]
        value = self._decode(spec, msg)
        if spec.name == "MG_SAVE":
            if value == 1.0:
                ev.save = True  # echoed as 1 (the set took), reads 0 again once the file is written
                ev.messages = [self.value_message(i, rp, override=1.0)]
                return
            if value != 0.0:
                self.refused += 1
                ev.texts.append((mavlink2.MAV_SEVERITY_WARNING, f"MG_SAVE {value:g} refused: allowed 0 or 1"))
            ev.messages = [self.value_message(i, rp)]
            return
        old = current_value(spec, rp)
        try:
            new = apply_value(spec, value, rp, self.cfg, t_ref_s)
        except ParamRefused as exc:
            self.refused += 1
            ev.texts.append((mavlink2.MAV_SEVERITY_WARNING, str(exc)))
            ev.messages = [self.value_message(i, rp)]  # the old value: the set did not happen
            return
        self.sets += 1
        ev.params = new
        ev.messages = [self.value_message(i, new)]
        ev.texts.append((mavlink2.MAV_SEVERITY_INFO, f"{spec.name} {old:g} -> {current_value(spec, new):g}"))

    def handle_command(self, msg: Any) -> ParamEvent:
        """A COMMAND_LONG addressed to our component: MAV_CMD_PREFLIGHT_STORAGE param1 = 1 asks
        for the save (the ACK follows it: :meth:`GuidanceLoop.param_file_written`); anything else
        is answered MAV_RESULT_UNSUPPORTED (param1 = 0, "read", too: values load only from the
        config file)."""
        ev = ParamEvent()
        cmd = int(msg.command)
        if cmd == mavlink2.MAV_CMD_PREFLIGHT_STORAGE and round(float(msg.param1)) == 1:
            ev.save = True
            ev.command_ack = (cmd, mavlink2.MAV_RESULT_IN_PROGRESS)
        else:
            ev.command_ack = (cmd, mavlink2.MAV_RESULT_UNSUPPORTED)
        return ev

    # ------------------------------------------------------------------ saving

    def changed(self, rp: RuntimeParams) -> list[tuple[ParamSpec, float]]:
        """The rows whose value in ``rp`` differs from the configured one."""
        return [(s, current_value(s, rp)) for s in self.table
                if s.key != "-" and current_value(s, rp) != current_value(s, self.configured)]

    def save_text(self, rp: RuntimeParams) -> str:
        """A TOML overlay of the changed keys to merge into the configuration file: whole arrays
        (``controller.q_diag`` …), ``reference.speed``, and, when a λ or k changed, every
        ``[[obstacles]]`` table (an array of tables is replaced whole)."""
        cfg = self.cfg
        lines = [f"# mavguide: parameters changed in flight (source config {cfg.source})",
                 "# merge these keys into the configuration to keep them"]
        keys = {s.key.split("[")[0] for s, _ in self.changed(rp)}
        ctrl = [(k, getattr(rp, k)) for k in ("q_diag", "r_diag", "r_rate_diag") if f"controller.{k}" in keys]
        if ctrl:
            lines.append("[controller]")
            lines += [f"{k} = [{', '.join(_num(v) for v in vals)}]" for k, vals in ctrl]
        if "reference.speed" in keys:
            lines += ["[reference]", f"speed = {_num(rp.speed)}"]
        if any(s.key.startswith("obstacles[") for s, _ in self.changed(rp)):
            # an array of tables is replaced whole: every obstacle, the tuned λ and k in place
            for j, ob in enumerate(cfg.obstacles[: self.n_obstacles]):  # not a mission's fence
                lines += ["[[obstacles]]", f'shape = "{ob.shape}"',
                          f"center_m = [{', '.join(_num(v) for v in ob.center_m)}]",
                          f"safe_radius_m = {_num(ob.safe_radius_m)}",
                          f"weight = {_num(rp.obstacle_weight[j])}",
                          f"sharpness = {_num(rp.obstacle_sharpness[j])}"]
                if ob.shape == "polygon":
                    verts = ", ".join(f"[{_num(x)}, {_num(y)}]" for x, y in ob.vertices_m)
                    lines.append(f"vertices_m = [{verts}]")
                if ob.inclusion:
                    lines += ["inclusion = true", f"radius_m = {_num(ob.radius_m)}"]
        return "\n".join(lines) + "\n"


def _num(v: float) -> str:
    return repr(float(v))


def _main(argv: Sequence[str] | None = None) -> int:
    print(markdown_table())
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())

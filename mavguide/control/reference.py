"""Reference augmentation (4): a path S(θ) with timing law θ = v_t·t -> the full 8-state reference.

x_r = [x_r, y_r, z_r, ψ_r, u_r, v_r = 0, w_r, r_r] with ψ_r = atan2(ẏ_r, ẋ_r),
u_r = √(ẋ_r² + ẏ_r²), w_r = ż_r, r_r = (ẋ_r ÿ_r − ẍ_r ẏ_r)/(ẋ_r² + ẏ_r²), and
η̈_r = [ẍ_r, ÿ_r, z̈_r, ṙ_r] for the backstepping law (18).  Every derivative is CasADi
automatic differentiation of the path expression in t — no finite differences.

ENU frame, metres, seconds, radians.  ψ_r from atan2 is in (−π, π]; :meth:`Reference.sample`
returns it unwrapped along time (yaw *errors* are wrapped where they are used).

Timing (``reference.timing``).  Every function here takes the *reference time* τ (s): θ = v_t·τ.
Under ``"clock"`` τ is the time since engage.  Under ``"progress"`` τ is a state of the NMPC that
advances at a chosen rate s = dτ/dt = v_θ/v_t ∈ [0, max_speed/v_t]; over one step s is constant,
so the reference the vehicle must follow is S(v_t·(τ₀ + s·t)), whose augmentation (4) is the
clock's at τ with every velocity scaled by s and η̈_r by s² (:func:`at_rate`): its heading ψ_r is
the path's tangent heading whatever s (also at s = 0, a reference at rest on the path).  The
position error splits along the path's unit tangent t̂(τ) into the lag e_l = t̂ᵀ(p − p_r) and
the contouring error e_c = (p − p_r) − e_l·t̂ (:func:`contour_lag`).
Pure: no I/O.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import Config, ReferenceConfig
from mavguide.errors import ConfigError, PathError

__all__ = ["PathError", "Reference", "at_rate", "build_reference", "contour_lag", "path_expr",
           "polyline_pieces", "tangent", "validate_config"]

#: one piece of a rounded polyline: (s0, s1, a, b, centre) (:func:`polyline_pieces`)
Piece = tuple[float, float, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]

MIN_HORIZONTAL_SPEED_M_S = 1e-3  # below this ψ_r = atan2(ẏ, ẋ) is undefined (Assumption 3.1)
MAX_ABS_VALUE = 1e6


def _natural_spline(knots: NDArray[np.float64], values: NDArray[np.float64]) -> NDArray[np.float64]:
    """Second derivatives M_i of the natural cubic spline through (knots, values) (n,)."""
    n = len(knots)
    m = np.zeros(n)
    if n < 3:
        return m
    h = np.diff(knots)
    a = np.zeros((n - 2, n - 2))
    rhs = np.zeros(n - 2)
    for i in range(1, n - 1):
        j = i - 1
        a[j, j] = 2.0 * (h[i - 1] + h[i])
        if j > 0:
            a[j, j - 1] = h[i - 1]
        if j < n - 3:
            a[j, j + 1] = h[i]
        rhs[j] = 6.0 * ((values[i + 1] - values[i]) / h[i] - (values[i] - values[i - 1]) / h[i - 1])
    m[1:-1] = np.linalg.solve(a, rhs)
    return m


def _spline_expr(theta: Any, waypoints: Sequence[Sequence[float]]) -> Any:
    """Natural cubic spline through ``waypoints`` (ENU, m), θ = cumulative chord length (m).

    Outside [0, total length] it continues along the end tangents (C², since a natural spline
    has zero curvature at its ends).
    """
    pts = np.asarray(waypoints, dtype=float)
    chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    if np.any(chords <= 1e-9):
        raise PathError("waypoints_m", "consecutive spline waypoints must differ")
    s = np.concatenate([[0.0], np.cumsum(chords)])
    out = []
    for k in range(3):
        y = pts[:, k]
        m = _natural_spline(s, y)
        pieces = []
        for i in range(len(s) - 1):
            h = s[i + 1] - s[i]
            a = theta - s[i]
            b = s[i + 1] - theta
            pieces.append(
                m[i] * b**3 / (6 * h) + m[i + 1] * a**3 / (6 * h)
                + (y[i] / h - m[i] * h / 6) * b + (y[i + 1] / h - m[i + 1] * h / 6) * a
            )
        h0, hn = s[1] - s[0], s[-1] - s[-2]
        slope0 = (y[1] - y[0]) / h0 - h0 * (2 * m[0] + m[1]) / 6
        slope_n = (y[-1] - y[-2]) / hn + hn * (m[-2] + 2 * m[-1]) / 6
        expr = y[-1] + slope_n * (theta - s[-1])  # after the end
        for i in range(len(s) - 2, -1, -1):
            expr = ca.if_else(theta < s[i + 1], pieces[i], expr)
        expr = ca.if_else(theta < s[0], y[0] + slope0 * (theta - s[0]), expr)
        out.append(expr)
    return ca.vertcat(*out)


def polyline_pieces(waypoints: Sequence[Sequence[float]], radius_m: float) -> list[Piece]:
    """The pieces of a polyline with rounded corners, in order along the path.

    Each piece is (s0, s1, a, b, c) over arc length s in [s0, s1] (m): a straight leg when
    ``c`` is empty, p(s) = a + (s − s0)·b (b the unit direction); an arc of radius R =
    ``radius_m`` otherwise, p(s) = c + R·(cos φ·a + sin φ·b) with φ = (s − s0)/R (a, b
    orthonormal: a from the centre to the arc's start, b the tangent there).  Each corner's arc
    is tangent to both legs, its tangent points R·tan(β/2) from the corner (β the turn angle).
    Raises :class:`PathError` when two waypoints coincide or an arc does not fit its legs.
    """
    pts = np.asarray(waypoints, dtype=float).reshape(-1, 3)
    legs = np.diff(pts, axis=0)
    lens = np.linalg.norm(legs, axis=1)
    if np.any(lens <= 1e-9):
        raise PathError("waypoints_m", "consecutive polyline waypoints must differ")
    dirs = legs / lens[:, None]
    cut = np.zeros(len(pts))  # how far before/after waypoint i the arc starts/ends (m)
    turn = np.zeros(len(pts))
    for i in range(1, len(pts) - 1):
        cosb = float(np.clip(dirs[i - 1] @ dirs[i], -1.0, 1.0))
        turn[i] = math.acos(cosb)
        if turn[i] > math.pi - 1e-6:
            raise PathError("waypoints_m", f"the polyline turns back on itself at waypoint {i}")
        cut[i] = radius_m * math.tan(0.5 * turn[i])
    for i in range(len(lens)):
        if cut[i] + cut[i + 1] > lens[i] + 1e-9:
            raise PathError("corner_radius_m", f"corner arcs of radius {radius_m:g} m need "
                            f"{cut[i] + cut[i + 1]:.3g} m of leg {i}, which is {lens[i]:.3g} m long")
    none = np.zeros(0)
    out: list[Piece] = []
    s = 0.0
    for i in range(len(lens)):
        start = pts[i] + cut[i] * dirs[i]
        length = lens[i] - cut[i] - cut[i + 1]
        out.append((s, s + length, start, dirs[i], none))
        s += length
        if i + 1 < len(pts) - 1 and turn[i + 1] > 1e-9:
            d1, d2 = dirs[i], dirs[i + 1]
            n = d2 - (d1 @ d2) * d1
            n /= np.linalg.norm(n)                 # toward the inside of the turn
            t1 = pts[i + 1] - cut[i + 1] * d1      # the arc's start, on leg i
            centre = t1 + radius_m * n
            arc = radius_m * turn[i + 1]
            out.append((s, s + arc, -n, d1, centre))
            s += arc
    return out


def _polyline_expr(theta: Any, waypoints: Sequence[Sequence[float]], radius_m: float) -> Any:
    """Polyline with rounded corners (:func:`polyline_pieces`), θ = arc length (m); before 0 and
    after the end it continues along the first and the last leg."""
    pieces = polyline_pieces(waypoints, radius_m)

    def piece(k: int) -> Any:
        s0, _, a, b, c = pieces[k]
        if c.size == 0:
            return ca.vertcat(*[a[j] + (theta - s0) * b[j] for j in range(3)])
        phi = (theta - s0) / radius_m
        return ca.vertcat(*[c[j] + radius_m * (ca.cos(phi) * a[j] + ca.sin(phi) * b[j]) for j in range(3)])

    expr = piece(len(pieces) - 1)  # the last leg, continued past the end
    for k in range(len(pieces) - 2, -1, -1):
        expr = ca.if_else(theta < pieces[k][1], piece(k), expr)
    return expr


def path_expr(cfg: ReferenceConfig, theta: Any) -> Any:
    """S(θ) of the configured family as a CasADi (3,) expression, ENU metres."""
    cx, cy, cz = cfg.center_m
    rx, ry = cfg.radius_m
    sx, sy, sz = cfg.start_m
    if cfg.path in ("circle", "ellipse"):
        a = theta + cfg.phase_rad
        return ca.vertcat(cx + rx * ca.cos(a), cy + ry * ca.sin(a), cz + cfg.z_cos_m * ca.cos(a))
    if cfg.path == "sinusoid":
        return ca.vertcat(sx + theta, sy + cfg.amplitude_m * ca.sin(cfg.wavenumber * theta), sz)
    if cfg.path == "line":
        d = cfg.direction
        return ca.vertcat(sx + d[0] * theta, sy + d[1] * theta, sz + d[2] * theta)
    if cfg.path == "figure8":
        return ca.vertcat(cx + rx * ca.sin(theta), cy + ry * ca.sin(theta) * ca.cos(theta), cz)
    if cfg.path == "helix":
        return ca.vertcat(cx + rx * ca.cos(theta), cy + ry * ca.sin(theta), cz + cfg.climb_m * theta)
    if cfg.path == "spline":
        return _spline_expr(theta, cfg.waypoints_m)
    if cfg.path == "polyline":
        return _polyline_expr(theta, cfg.waypoints_m, cfg.corner_radius_m)
    raise PathError("path", f"unknown path {cfg.path!r}")


def _d(expr: Any, t: Any) -> Any:
    return ca.jacobian(expr, t)


def augment(pos: Any, t: Any) -> tuple[Any, Any]:
    """Reference augmentation (4) of a position expression ``pos(t)`` (3,) by AD in ``t``.

    Returns (x_r (8,), η̈_r (4,)) as CasADi expressions.
    """
    vel = _d(pos, t)
    acc = _d(vel, t)
    xd, yd, zd = vel[0], vel[1], vel[2]
    xdd, ydd = acc[0], acc[1]
    sp2 = xd**2 + yd**2
    psi = ca.atan2(yd, xd)
    u_r = ca.sqrt(sp2)
    r_r = (xd * ydd - xdd * yd) / sp2
    r_r_dot = _d(r_r, t)
    x_ref = ca.vertcat(pos[0], pos[1], pos[2], psi, u_r, 0.0, zd, r_r)
    eta_ddot = ca.vertcat(acc[0], acc[1], acc[2], r_r_dot)
    return x_ref, eta_ddot


def at_rate(xr: Any, acc: Any, rate: Any, lib: Any = np) -> tuple[Any, Any]:
    """(x_r, η̈_r) of the reference whose time advances at dτ/dt = ``rate`` (constant), from the
    clock's (``rate`` = 1) ``xr`` (8,) and ``acc`` (4,) at the same τ: the velocities u_r, v_r,
    w_r, r_r scale by ``rate``, η̈_r by ``rate``² (d/dt S(v_t(τ₀ + s·t)) = s·Ṡ, d²/dt² = s²·S̈);
    position and ψ_r are unchanged.  ``lib`` numpy (arrays) or casadi (expressions)."""
    if lib is np:
        x = np.asarray(xr, float).copy()
        x[4:8] *= rate
        return x, np.asarray(acc, float) * rate * rate
    return ca.vertcat(xr[0:4], rate * xr[4:8]), rate * rate * acc


def tangent(xr: Any, lib: Any = np) -> Any:
    """The path's unit tangent t̂ (3,) at a clock reference ``xr`` (8,): (cos ψ_r·u_r, sin ψ_r·u_r,
    w_r) normalised, the direction of Ṡ (u_r > 0 by Assumption 3.1).  ENU."""
    if lib is np:
        v = np.array([math.cos(xr[3]) * xr[4], math.sin(xr[3]) * xr[4], xr[6]])
        return v / max(float(np.linalg.norm(v)), 1e-12)
    v = ca.vertcat(ca.cos(xr[3]) * xr[4], ca.sin(xr[3]) * xr[4], xr[6])
    return v / ca.sqrt(ca.dot(v, v) + 1e-24)


def contour_lag(p: Any, xr: Any, lib: Any = np) -> tuple[Any, Any]:
    """(e_c (3,), e_l) of position ``p`` (3,) against the clock reference ``xr`` (8,) at the same τ:
    e = p − p_r, the lag e_l = t̂ᵀe (m; > 0: ahead of the reference point) and the contouring error
    e_c = e − e_l·t̂ (m, orthogonal to t̂).  ENU."""
    t = tangent(xr, lib)
    if lib is np:
        e = np.asarray(p, float)[0:3] - np.asarray(xr, float)[0:3]
        el = float(t @ e)
        return e - el * t, el
    e = p[0:3] - xr[0:3]
    el = ca.dot(t, e)
    return e - el * t, el


def _mapped(cache: dict[int, ca.Function], fn: ca.Function, n: int) -> ca.Function:
    """``fn.map(n)``, built once per ``n`` and kept in ``cache``."""
    mapped = cache.get(n)
    if mapped is None:
        mapped = cache[n] = fn.map(n)
    return mapped


class _PointEval:
    """One numeric evaluation of the reference Function ``(t, offset[3], speed, phase) -> (xr[8],
    acc[4])`` through CasADi's :meth:`Function.buffer` (its virtual machine on numpy memory that
    stays bound: the same numbers as :meth:`Function.call`, bit for bit, at about a tenth of its
    cost: the daemon's tick record evaluates one per tick).  Outputs are scattered from their
    nonzeros (a circle's v_r and w_r are structural zeros).  One evaluation at a time (a lock:
    the bound memory is shared)."""

    def __init__(self, fn: ca.Function) -> None:
        assert all(fn.sparsity_in(i).is_dense() for i in range(4))  # symbols: dense
        self._fn = fn
        self._lock = threading.Lock()
        self._rows = [np.asarray(fn.sparsity_out(i).row(), dtype=np.intp) for i in range(2)]
        self._args = [np.zeros(fn.sparsity_in(i).nnz()) for i in range(4)]
        self._res = [np.zeros(fn.sparsity_out(i).nnz()) for i in range(2)]
        self._buf, self._eval = fn.buffer()  # the buffer keeps the evaluation's memory alive
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, a.data)  # type: ignore[call-arg]  # (the size comes with the buffer)
        for i, r in enumerate(self._res):
            self._buf.set_res(i, r.data)  # type: ignore[call-arg]

    def __reduce__(self) -> tuple[type[_PointEval], tuple[ca.Function]]:
        return _PointEval, (self._fn,)  # pickled as its Function (a Reference pickles as before)

    def __call__(self, t_s: float, offset_m: ArrayLike, speed: float, phase: float
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(x_r (8,), η̈_r (4,)) at reference time ``t_s`` (s), path offset ``offset_m`` (3,) ENU m,
        timing θ = ``speed``·t + ``phase``: new arrays."""
        xr, acc = np.zeros(8), np.zeros(4)
        t, off, sp, ph = self._args
        with self._lock:
            t[0], sp[0], ph[0] = t_s, speed, phase
            off[:] = offset_m
            self._eval()
            xr[self._rows[0]] = self._res[0]
            acc[self._rows[1]] = self._res[1]
        return xr, acc


class _PositionsEval:
    """S(θ) at ``n`` reference times through the ``n``-mapped Function ``(t, speed, phase) -> pos[3]``'s
    :meth:`Function.buffer`, as :class:`_PointEval` does for one point: the same numbers as calling
    the mapped Function, bit for bit, without its per-call conversion (the progress step's look
    ahead for a blocked path samples 41 points a tick near an obstacle: about 0.2–0.3 ms through
    the call).  Outputs are scattered from their nonzeros (a path may have a structural zero
    coordinate).  One evaluation at a time (a lock: the bound memory is shared)."""

    def __init__(self, fn: ca.Function, n: int) -> None:
        self._fn, self._n = fn, int(n)
        mapped = fn.map(self._n)
        assert all(mapped.sparsity_in(i).is_dense() for i in range(3))  # symbols: dense
        self._lock = threading.Lock()
        sp = mapped.sparsity_out(0)
        self._cols = np.asarray(sp.get_col(), dtype=np.intp)
        self._rows = np.asarray(sp.row(), dtype=np.intp)
        self._args = [np.zeros(mapped.sparsity_in(i).nnz()) for i in range(3)]
        self._res = np.zeros(sp.nnz())
        self._buf, self._eval = mapped.buffer()  # the buffer keeps the evaluation's memory alive
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, a.data)  # type: ignore[call-arg]  # (the size comes with the buffer)
        self._buf.set_res(0, self._res.data)  # type: ignore[call-arg]

    def __reduce__(self) -> tuple[type[_PositionsEval], tuple[ca.Function, int]]:
        return _PositionsEval, (self._fn, self._n)  # pickled as its Function and n

    def __call__(self, ts: NDArray[np.float64], speed: float, phase: float) -> NDArray[np.float64]:
        """S (n, 3), ENU m, at reference times ``ts`` (n,) s with θ = ``speed``·t + ``phase``: a new array."""
        out = np.zeros((self._n, 3))
        t, sp, ph = self._args
        with self._lock:
            t[:] = ts
            sp[:] = speed
            ph[:] = phase
            self._eval()
            out[self._cols, self._rows] = self._res
        return out


class Reference:
    """The augmented reference x_r(t) of a configured path.

    ``offset_m`` translates the path (ENU, m; ``mavguide check`` places it where the vehicle
    starts).  The daemon and the NMPC never translate the path: they hand over positions in the
    path frame (the daemon's ``origin = "engage"`` moves the state, see the companion).
    The symbolic form :meth:`expr` is what the NMPC embeds (t as a parameter); the numeric
    form :meth:`at` / :meth:`sample` is for the backstepping law, logs and tests.
    """

    def __init__(self, cfg: ReferenceConfig) -> None:
        self.cfg = cfg
        t = ca.SX.sym("t")
        off = ca.SX.sym("off", 3)
        speed, phase = ca.SX.sym("speed"), ca.SX.sym("phase")
        x_ref, eta_ddot = augment(path_expr(cfg, speed * t + phase) + off, t)
        self._fn = ca.Function("xref", [t, off, speed, phase], [x_ref, eta_ddot],
                               ["t", "offset", "speed", "phase"], ["xr", "acc"])
        self._pos_fn = ca.Function("pos", [t], [path_expr(cfg, cfg.speed * t)])
        self._pos_timed = ca.Function("pos_timed", [t, speed, phase], [path_expr(cfg, speed * t + phase)])
        self._many: dict[int, ca.Function] = {}
        self._many_pos: dict[int, _PositionsEval] = {}
        self._at = _PointEval(self._fn)

    @property
    def timing(self) -> tuple[float, float]:
        """The configured timing law (v_t, φ) = (``speed``, 0): θ = v_t·t."""
        return float(self.cfg.speed), 0.0

    @property
    def function(self) -> ca.Function:
        """CasADi Function ``(t, offset[3], speed, phase) -> (xr[8], acc[4])``, θ = speed·t + phase."""
        return self._fn

    def expr(self, t: Any, offset: Any = (0.0, 0.0, 0.0),
             timing: tuple[Any, Any] | None = None) -> tuple[Any, Any]:
        """Symbolic (x_r, η̈_r) at symbolic time ``t`` (s) with translation ``offset`` (3,) and the
        timing law θ = v_t·t + φ, ``timing`` = (v_t, φ) (symbolic or numbers; default the
        configured :attr:`timing`): the NMPC passes them as parameters of its problem."""
        speed, phase = self.timing if timing is None else timing
        xr, acc = self._fn(t, offset, speed, phase)
        return xr, acc

    def at(
        self, t_s: float, offset_m: ArrayLike = (0.0, 0.0, 0.0), timing: tuple[float, float] | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Numeric (x_r (8,), η̈_r (4,)) at ``t_s``; ψ_r in (−π, π]; ``timing`` as :meth:`expr`."""
        speed, phase = self.timing if timing is None else timing
        return self._at(float(t_s), offset_m, float(speed), float(phase))

    def at_rate(
        self, t_s: float, rate: float, offset_m: ArrayLike = (0.0, 0.0, 0.0),
        timing: tuple[float, float] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Numeric (x_r (8,), η̈_r (4,)) at reference time ``t_s`` advancing at dτ/dt = ``rate``
        (:func:`at_rate`; ``rate`` = 1 is :meth:`at`); ``timing`` as :meth:`expr`."""
        xr, acc = self.at(t_s, offset_m, timing)
        return at_rate(xr, acc, rate)

    def sample(
        self, ts_s: ArrayLike, offset_m: ArrayLike = (0.0, 0.0, 0.0),
        timing: tuple[float, float] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """x_r (n, 8) with ψ_r unwrapped along ``ts_s``, and η̈_r (n, 4); ``timing`` as :meth:`expr`."""
        ts = np.asarray(ts_s, dtype=float).ravel()
        n = len(ts)
        fn = _mapped(self._many, self._fn, n)
        speed, phase = self.timing if timing is None else timing
        xr, acc = fn(ca.DM(ts).T, ca.repmat(ca.DM(np.asarray(offset_m, float)), 1, n),
                     ca.DM.ones(1, n) * speed, ca.DM.ones(1, n) * phase)
        x = np.asarray(xr).T.copy()
        x[:, 3] = np.unwrap(x[:, 3])
        return x, np.asarray(acc).T.copy()

    def positions(self, ts_s: ArrayLike, timing: tuple[float, float] | None = None) -> NDArray[np.float64]:
        """S(θ) (n, 3), ENU m, at θ = v_t·t + φ for ``ts_s`` (s; ``timing`` (v_t, φ) as :meth:`expr`,
        no offset): the positions of :meth:`sample` without the augmentation's derivatives, a
        fraction of its cost."""
        ts = np.asarray(ts_s, dtype=float).ravel()
        n = len(ts)
        fn = self._many_pos.get(n)
        if fn is None:
            fn = self._many_pos[n] = _PositionsEval(self._pos_timed, n)
        speed, phase = self.timing if timing is None else timing
        return fn(ts, float(speed), float(phase))

    def position(self, t_s: float) -> NDArray[np.float64]:
        """S(v_t·t) without offset (3,), ENU m."""
        return np.asarray(self._pos_fn(t_s)).ravel()

    def validate(self, duration_s: float, step_s: float = 0.02) -> None:
        """Check Assumption 3.1 on [0, duration_s]: finite, bounded, horizontal speed > 0.

        Raises :class:`PathError` naming the config key to change.
        """
        key = {
            "circle": "radius_m", "ellipse": "radius_m", "figure8": "radius_m", "helix": "radius_m",
            "line": "direction", "sinusoid": "speed", "spline": "waypoints_m",
            "polyline": "waypoints_m",
        }[self.cfg.path]
        n = int(min(max(duration_s / step_s, 10), 20000)) + 1
        ts = np.linspace(0.0, duration_s, n)
        x, acc = self.sample(ts)
        t0 = ca.SX.sym("t")
        vel = ca.Function("v", [t0], [_d(path_expr(self.cfg, self.cfg.speed * t0), t0)]).map(n)
        v = np.asarray(vel(ca.DM(ts).T))
        hs = np.hypot(v[0], v[1])
        worst = int(np.argmin(hs))
        if not np.all(np.isfinite(hs)) or hs[worst] < MIN_HORIZONTAL_SPEED_M_S:
            raise PathError(
                key,
                f"{self.cfg.path} path has horizontal speed {hs[worst]:.3g} m/s at t = {ts[worst]:.2f} s: "
                f"ψ_r = atan2(ẏ_r, ẋ_r) is undefined there (Assumption 3.1); allowed: speed >= "
                f"{MIN_HORIZONTAL_SPEED_M_S:g} m/s everywhere on [0, {duration_s:g}] s",
            )
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(acc))):
            raise PathError(key, "path or its derivatives are not finite (Assumption 3.1)")
        big = max(float(np.max(np.abs(x[:, [0, 1, 2, 4, 6, 7]]))), float(np.max(np.abs(acc))))
        if big > MAX_ABS_VALUE:
            raise PathError(
                key, f"path or its derivatives reach {big:.3g}: unbounded (Assumption 3.1); "
                f"allowed: below {MAX_ABS_VALUE:g}"
            )


def build_reference(cfg: ReferenceConfig) -> Reference:
    """The augmented reference of ``cfg`` (raises :class:`PathError` on a bad path)."""
    return Reference(cfg)


def mean_speed_m_s(ref: Reference) -> float:
    """The mean path speed of a reference at its configured timing law (m/s): mean ‖η̇_r‖ (the
    horizontal speed and the climb rate) over one period of a periodic path (circle, ellipse,
    figure-8, helix: 2π / v_t), else over ``duration_s``, 2000 samples."""
    cfg = ref.cfg
    periodic = cfg.path in ("circle", "ellipse", "figure8", "helix")
    ts = np.linspace(0.0, 2.0 * math.pi / cfg.speed if periodic else cfg.duration_s, 2001)[:-1]
    x, _ = ref.sample(ts)
    return float(np.mean(np.hypot(x[:, 4], x[:, 6])))


def derivative_bounds(ref: Reference, duration_s: float) -> tuple[float, float]:
    """(η̄₁, η̄₂) = (max ‖η̇_r‖∞, max ‖η̈_r‖∞) over [0, duration_s], sampled every 20 ms.

    η̇_r = R(ψ_r) v_br; these are the bounds of Lemma 4.2 / Theorem 4.3.
    """
    ts = np.linspace(0.0, duration_s, int(max(duration_s / 0.02, 10)) + 1)
    x, acc = ref.sample(ts)
    c, s = np.cos(x[:, 3]), np.sin(x[:, 3])
    eta_dot = np.stack([c * x[:, 4], s * x[:, 4], x[:, 6], x[:, 7]], axis=1)
    return float(np.max(np.abs(eta_dot))), float(np.max(np.abs(acc)))


def validate_config(cfg: Config) -> Reference:
    """The reference of ``cfg``, checked against Assumption 3.1 over the run plus ten steps.

    The loader (:mod:`mavguide.config`) checks types and ranges only, so it stays a leaf of the
    package; whoever is about to fly a configuration (``Guidance``, ``mavguide check``) calls this.
    Raises :class:`ConfigError` naming ``cfg.source`` and the ``reference.*`` key to change.
    """
    try:
        ref = build_reference(cfg.reference)
        ref.validate(cfg.reference.duration_s + 10.0 * cfg.controller.dt_s)
    except PathError as exc:
        raise ConfigError(f"{cfg.source}: key 'reference.{exc.key}': {exc}") from None
    return ref

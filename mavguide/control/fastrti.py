"""``controller.solver = "fastrti"``: the RTI step of (8) as compiled C, Riccati + active set.

The same real-time iteration as ``rti`` (one Gauss–Newton SQP step from the shifted previous
plan, x̂₀ pinned, multiple shooting with the defects of the guess, the input box, the one
stage-0 row of the stability mode and its slack) — the same QP, solved to its unique optimum —
but without CasADi's ``sqpmethod`` and its sparse QP interface:

- The NLP is taken from :meth:`Nmpc._residuals` itself, built for N = 2; its residuals and
  constraints are split by stage (stage 0 with the row and the slack, a generic stage
  1 ≤ i < N at time t = t_k + iδ, the terminal stage).  That the split is exact (no residual or
  constraint couples two stages other than the dynamics' −x̂_{i+1}) is checked when building;
  a problem that does not split is not handled here (``build`` returns None, ``rti`` flies).
- Each stage's Gauss–Newton blocks (H = 2JᵀJ, ∇f, A, B, defect, row) are CasADi-generated C
  whose parameter input is the NLP's ``p``, run-time parameters included (Q, R, R_Δ, λ, k, the
  timing law: :class:`~mavguide.control.runtime.RuntimeParams`), so tuning them compiles nothing;
  in the ``"discrete"`` mode stage 0's H_uu also holds λ·∇²row, the certificate's curvature
  weighted by the previous tick's row multiplier λ (an input of the call, as ``rti`` passes it to
  ``sqpmethod``; the call returns this tick's);
  the QP is solved by the C in :mod:`mavguide.control.fastrti_qp` (Riccati recursion inside a
  primal–dual active-set loop, warm-started with the previous tick's working set).  Because the
  horizon is a run-time argument, one library serves every N (horizon adaptation compiles
  nothing new).
- The sizes are the NMPC's: 8 states and 4 inputs (the box ±u_max), or 9 and 5 under
  ``reference.timing = "progress"`` (the reference time τ and its rate, boxed [0, s_max]); the
  linear cost terms (the progress reward) are split by stage like the residuals and enter each
  stage's gradient.
- The C (the generated stage functions, the problem's ``#define``s and the shipped QP file
  ``fastrti_qp.c``) is compiled once per problem with the system C compiler (``$CC``, else
  ``gcc``, else ``cc``) into a cache folder (``$MAVGUIDE_CACHE_DIR``, else
  ``$XDG_CACHE_HOME/mavguide``, else ``~/.cache/mavguide``), keyed by a hash of the source, the
  flags, the compiler (its path, target and version) and the machine (OS, architecture), so a
  cache shared between machines or compilers never loads a foreign library.  Libraries are kept
  least-recently-used first up to :data:`CACHE_MAX_LIBS` files and :data:`CACHE_MAX_BYTES`
  (``mavguide tune`` used to make one per weight set).  Without a compiler, or when the build
  or the load fails, ``build`` returns None and the NMPC uses ``rti`` (same problem,
  interpreted), with one WARNING per cause naming it (a compiler's errors are quoted and kept in
  ``fr_<key>.log`` in the cache folder); a failed build is remembered for the process, so the
  compiler runs once, not once per horizon.
- One ctypes call per tick on buffers allocated once; the QP's status is read from its return
  code: anything but "solved" makes the step fly h(x) (``Plan.status`` names the reason).

Pure in the sense of the control package: no clock, no sockets; the only side effect is the
compile cache on first use.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from mavguide.control import backstepping as bs
from mavguide.control.fastrti_qp import SOURCE
from mavguide.control.model import NU, NX
from mavguide.control.plan import Layout, Plan

if TYPE_CHECKING:
    from mavguide.control.nmpc import Nmpc

__all__ = ["CACHE_MAX_BYTES", "CACHE_MAX_LIBS", "STATUS", "FastRtiStep", "build", "cache_key",
           "cancel_compiles", "compiler", "generate_source", "prune_cache", "toolchain"]

log = logging.getLogger(__name__)

STAGE_LEN = 228  # the stage block of the C for 8 states and 4 inputs (see fastrti_qp.SOURCE)
EPS_HESS = 1e-8  # sqpmethod's regularisation in the rti path (hess = 2JᵀJ + 1e-8·I)
STATUS = {0: "fastrti", 1: "qp_max_iter", 2: "qp_not_positive_definite", 3: "qp_nonfinite",
          4: "linearisation_failed"}

#: The compile cache keeps at most this many libraries and bytes (least recently used go first).
CACHE_MAX_LIBS = 16
CACHE_MAX_BYTES = 256 * 2**20
FLAGS = ("-O2", "-fPIC", "-shared")

_LOCK = threading.Lock()
_LIBS: dict[str, ctypes.CDLL] = {}
_FAILED: dict[str, str] = {}   # cache key -> why the compiled path is not used (this process)
_WARNED: set[str] = set()      # causes already logged
_TOOLCHAINS: dict[str, str] = {}  # compiler path -> its identity (target, version)
_RUNNING: set[subprocess.Popen[str]] = set()  # compiles in progress (cancel_compiles kills them)
_CANCELS = [0]  # how often cancel_compiles ran: a compile that saw it change was cancelled


class _Cancelled(subprocess.SubprocessError):
    """A compile killed by :func:`cancel_compiles`: neither remembered as a failure nor warned about."""


def stage_len(nx: int, nu: int) -> int:
    """Length of the C's stage block for ``nx`` states and ``nu`` inputs: H_xx, H_xu, H_uu, g_x,
    g_u, A, B, d (:data:`STAGE_LEN` for 8 and 4)."""
    return 2 * nx * nx + 2 * nx * nu + nu * nu + 2 * nx + nu


def compiler() -> str | None:
    """The C compiler to use: ``$CC``, else ``gcc``, else ``cc`` on PATH; None if there is none."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    return shutil.which("gcc") or shutil.which("cc")


def toolchain(cc: str) -> str:
    """What the library built by ``cc`` depends on besides the source: the compiler (path, target
    triple, version) and the machine (OS, architecture, byte order); memoised per compiler."""
    ident = _TOOLCHAINS.get(cc)
    if ident is None:
        parts = [cc]
        for arg in ("-dumpmachine", "-dumpversion"):
            try:
                r = subprocess.run([cc, arg], capture_output=True, text=True, timeout=10, check=False)
                parts.append(r.stdout.strip() if r.returncode == 0 else f"?{r.returncode}")
            except (OSError, subprocess.SubprocessError) as exc:
                parts.append(f"?{type(exc).__name__}")
        parts += [platform.system(), platform.machine(), sys.byteorder]
        ident = _TOOLCHAINS[cc] = " | ".join(parts)
    return ident


def cache_key(src: str, cc: str) -> str:
    """The cache key of the library of ``src`` built by ``cc`` (24 hex digits)."""
    text = "\0".join([src, " ".join(FLAGS), toolchain(cc)])
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def cache_dir() -> Path:
    """Where compiled libraries are kept (created on demand)."""
    env = os.environ.get("MAVGUIDE_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "mavguide"


def _blocks(expr: Any, w: Any, edges: list[int]) -> list[set[int]]:
    """For each entry of ``expr``: the set of blocks of ``w`` (split at ``edges``) it depends on."""
    sp = ca.jacobian(expr, w).sparsity()
    rows, cols = sp.get_triplet()
    out: list[set[int]] = [set() for _ in range(expr.shape[0])]
    for r, c in zip(rows, cols, strict=True):
        out[r].add(int(np.searchsorted(edges, c, side="right")) - 1)
    return out


def _is_const(expr: Any, value: NDArray[np.float64]) -> bool:
    sx = ca.SX(expr)
    if not sx.is_constant():
        return False
    return bool(np.array_equal(np.asarray(ca.evalf(sx), float), value))


def _dense(name: str, inputs: list[Any], out: Any) -> ca.Function:
    """A Function with one dense output (the C reads every entry, structural zeros included)."""
    return ca.Function(name, inputs, [ca.densify(out)])


def _gn(res: Any, v: Any) -> tuple[Any, Any]:
    """Gauss–Newton Hessian 2JᵀJ and gradient 2Jᵀr of ‖res‖² in ``v``."""
    j = ca.jacobian(res, v)
    return 2.0 * ca.mtimes(j.T, j), 2.0 * ca.mtimes(j.T, res)


def generate_source(nmpc: Nmpc, extras: Callable[[Any], Any] | None = None
                    ) -> tuple[str, dict[str, Any]] | None:
    """The complete C of the problem of ``nmpc`` (generated stage functions + the QP), and facts
    about it; None if the NLP does not split by stage (see the module docstring).

    The sizes come from the NMPC: 8 states and 4 inputs, or 9 and 5 under progress timing (the
    reference time τ and its rate, boxed [0, s_max]).  The extras (the reference at the tick and
    one step later) are :meth:`Nmpc._ref_pair` of the solution's x̂₀, û₀ (``extras`` is not used)."""

    ctrl = nmpc.ctrl
    dt = ctrl.dt_s
    mode = getattr(nmpc, "mode", "paper" if nmpc.stability else "off")
    nx, nu = getattr(nmpc, "nx", NX), getattr(nmpc, "nu", NU)
    ns = 1 if nmpc.stability else 0
    lay = Layout(2, ns, nx, nu)
    w = ca.SX.sym("w", lay.nw)
    p = ca.SX.sym("p", nmpc.n_params)
    r, lin, g = nmpc._residuals(w, p, lay)
    lin = ca.vertcat(ca.SX(lin))  # one entry per linear cost term (the slack's, the progress rewards)
    n_row = g.shape[0] - 2 * nx
    if n_row not in (0, 1) or (n_row == 1) != (mode != "off") or (ns == 1 and n_row == 0):
        return None
    x1, x2 = lay.x_at(1), lay.x_at(2)
    edges = [0, x1, x2]

    def split(expr: Any) -> list[list[int]] | None:
        out: list[list[int]] = [[], [], []]
        for k, bl in enumerate(_blocks(expr, w, edges)):
            if len(bl) > 1:
                return None  # a term couples two stages
            out[min(bl) if bl else 0].append(k)
        return out

    groups, lin_groups = split(r), split(lin)
    if groups is None or lin_groups is None:
        return None
    dyn0, dyn1 = g[0:nx], g[nx + n_row: 2 * nx + n_row]
    eye = -np.eye(nx)
    if not (_is_const(ca.jacobian(dyn0, w[x1: x1 + nx]), eye)
            and _is_const(ca.jacobian(dyn1, w[x2: x2 + nx]), eye)):
        return None
    if _blocks(dyn0, w, edges) and any(b - {0, 1} for b in _blocks(dyn0, w, edges)):
        return None
    if any(b - {1, 2} for b in _blocks(dyn1, w, edges)):
        return None
    row = g[nx] if n_row else ca.SX(0.0)
    if n_row:
        if _blocks(ca.vertcat(row), w, edges)[0] - {0}:
            return None
        if ns and not _is_const(ca.jacobian(row, w[lay.slack_at]), np.array([[-1.0]])):
            return None

    def part(expr: Any, grp: list[int]) -> Any:
        return ca.vertcat(*[expr[k] for k in grp]) if grp else ca.SX.zeros(0, 1)

    r0, r1, r2 = (part(r, grp) for grp in groups)
    l0, l1, l2 = (ca.sum1(part(lin, grp)) if grp else ca.SX(0.0) for grp in lin_groups)
    big = [ca.Function(f"g{k}", [w, p], [e]) for k, e in enumerate([r0, r1, r2, dyn0, dyn1, row, l0, l1, l2])]
    fr0, fr1, fr2, fd0, fd1, frow, fl0, fl1, fl2 = big

    def stage_block(res: Any, lin_i: Any, dyn: Any, x: Any, u: Any, huu: Any = None) -> Any:
        v = ca.vertcat(x, u)
        h, gr = _gn(res, v)
        gr = gr + ca.gradient(lin_i, v)  # a linear term: its gradient, no curvature
        if huu is not None:  # the Lagrangian's share of the certificate row (stage 0, "discrete")
            h[nx:, nx:] = h[nx:, nx:] + huu
        a, b = ca.jacobian(dyn, x), ca.jacobian(dyn, u)
        return ca.vertcat(ca.vec(h[0:nx, 0:nx]), ca.vec(h[0:nx, nx:]), ca.vec(h[nx:, nx:]),
                          gr[0:nx], gr[nx:], ca.vec(a), ca.vec(b), dyn)

    # stage 0: z0 = [x̂₀, û₀, s₀, x̂₁]
    z0 = ca.SX.sym("z0", x1 + nx)
    w_0 = ca.vertcat(z0, ca.SX.zeros(lay.nw - x1 - nx))
    xs0, us0 = z0[0:nx], z0[nx: nx + nu]
    rs0, ds0, rows0, lins0 = fr0(w_0, p), fd0(w_0, p), frow(w_0, p), fl0(w_0, p)
    if n_row:
        row_out = ca.vertcat(ca.jacobian(rows0, us0).T, rows0,
                             ca.gradient(lins0, z0[lay.slack_at]) if ns else 0.0)
    else:
        row_out = ca.SX.zeros(nu + 2)
    # λ·∇²row: the certificate row's curvature weighted by its multiplier λ (an input: the
    # previous tick's), as rti's hess_lag adds it (Nmpc.certificate_curvature)
    lam_c = ca.SX.sym("lam_c")
    huu0 = lam_c * nmpc.certificate_curvature(xs0, us0, p) if mode == "discrete" else None
    # (the slack's linear term does not depend on x̂₀, û₀: the QP weights s itself, FR_SLACKW)
    s0 = _dense("fr_s0", [z0, p, lam_c], ca.vertcat(stage_block(rs0, lins0, ds0, xs0, us0, huu0), row_out))
    c0 = _dense("fr_c0", [z0[0:x1], p], ca.dot(rs0, rs0) + lins0)  # r0, lin depend on block 0 only
    # a generic stage i at t: the NLP's stage 1 with t_k = t − δ
    zs = ca.SX.sym("zs", 2 * nx + nu)
    t = ca.SX.sym("t")
    p1 = ca.vertcat(t - dt, p[1:])
    w_1 = ca.vertcat(ca.SX.zeros(x1), zs, ca.SX.zeros(lay.nw - x1 - zs.shape[0]))
    rs1, ds1, lins1 = fr1(w_1, p1), fd1(w_1, p1), fl1(w_1, p1)
    sg = _dense("fr_sg", [zs, t, p], stage_block(rs1, lins1, ds1, zs[0:nx], zs[nx: nx + nu]))
    cg = _dense("fr_cg", [zs[0: nx + nu], t, p], ca.dot(rs1, rs1) + lins1)
    # the terminal stage at t: the NLP's stage 2 with t_k = t − 2δ
    zt = ca.SX.sym("zt", nx)
    w_2 = ca.vertcat(ca.SX.zeros(x2), zt)
    p2 = ca.vertcat(t - 2.0 * dt, p[1:])
    rs2, lins2 = fr2(w_2, p2), fl2(w_2, p2)
    h2, g2 = _gn(rs2, zt)
    g2 = g2 + ca.gradient(lins2, zt)
    tm = _dense("fr_tm", [zt, t, p], ca.vertcat(ca.vec(h2), g2))
    ct = _dense("fr_ct", [zt, t, p], ca.dot(rs2, rs2) + lins2)
    # the tick's certificate and (7e) value for û₀ (backstepping's formulas, σ from the centres in
    # p), against the reference of Nmpc._ref_pair (progress: at τ̂₀ advancing at û₀'s rate)
    a1, a2 = ctrl.alpha1, ctrl.alpha2
    xc, uc = ca.SX.sym("xc", nx), ca.SX.sym("uc", nu)
    xr0, acc0, xr1, acc1 = nmpc._ref_pair(xc, uc, p)
    ex_expr = ca.vertcat(xr0, acc0, xr1, acc1)
    ex = _dense("fr_ex", [xc, uc, p], ex_expr)
    x8, u4 = xc[0:NX], uc[0:NU]
    sigma = nmpc.sigma_of(xc, p) if nmpc.obstacles else 0.0
    bound, v0, v1h = bs.certificate_bound(x8, xr0, acc0, xr1, acc1, nmpc.model, a1, a2, nmpc._step,
                                          ctrl.u_max, ctrl.certificate_beta, ctrl.certificate_kappa, sigma,
                                          ctrl.certificate_v_min, ca)
    uh = ca.fmin(ca.fmax(bs.h(x8, xr0, acc0, nmpc.model, a1, a2, ca), -ctrl.u_max), ctrl.u_max)
    if nu > NU:  # the projection line keeps the rate: sat h's "rate" is û₀'s own
        uh = ca.vertcat(uh, uc[NU:])
    cb = _dense("fr_cb", [xc, uc, p], ca.vertcat(bound, v0, v1h, uh))
    fq = _dense("fr_q", [xc, uc, p], bs.lyapunov(nmpc._step(x8, u4), xr1, acc1, a1, a2, ca))
    fcon = _dense("fr_con", [xc, uc, p], bs.contraction(x8, u4, xr0, acc0, nmpc.model, a1, a2, ca))
    f_full = getattr(nmpc, "_f_full", nmpc._step)
    ff1 = _dense("fr_f1", [xc, uc, p], f_full(xc, uc))
    funcs = [s0, sg, tm, c0, cg, ct, ex, cb, fq, fcon, ff1]
    sl = stage_len(nx, nu)
    assert s0.size1_out(0) == sl + nu + 2
    assert sg.size1_out(0) == sl
    assert tm.size1_out(0) == nx * nx + nx
    cg_gen = ca.CodeGenerator("fr_gen", {"casadi_int": "int", "with_header": False})
    for f in funcs:
        cg_gen.add(f)
    lo = [-float(ctrl.u_max)] * NU + [0.0] * (nu - NU)
    hi = [float(ctrl.u_max)] * NU + [float(getattr(nmpc, "rate_max", 1.0))] * (nu - NU)
    defines = {
        "FR_NX": nx, "FR_NU": nu,
        "FR_ULO": "{" + ", ".join(map(repr, lo)) + "}", "FR_UHI": "{" + ", ".join(map(repr, hi)) + "}",
        "FR_NP": nmpc.n_params,
        # progress: the rate's box top is p's last entry, s_cap (clamped to the compiled top)
        "FR_CAP_AT": nmpc.n_params - 1 if getattr(nmpc, "progress", False) else -1,
        "FR_NS": ns, "FR_HAS_ROW": n_row, "FR_SLACK_AT": lay.slack_at,
        "FR_DT": repr(float(dt)), "FR_EPS": repr(EPS_HESS),
        "FR_SLACKW": repr(float(ctrl.slack_weight)), "FR_MAXIT": ctrl.fastrti_max_iter,
        "FR_NOUT": 1 + ex_expr.shape[0], "FR_PROJECT": int(mode == "discrete"),
        "FR_CAS_ARG": max(f.sz_arg() for f in funcs), "FR_CAS_RES": max(f.sz_res() for f in funcs),
        "FR_CAS_IW": max(1, *(f.sz_iw() for f in funcs)), "FR_CAS_W": max(1, *(f.sz_w() for f in funcs)),
    }
    head = "".join(f"#define {k} {v}\n" for k, v in defines.items())
    return cg_gen.dump() + "\n" + head + SOURCE, defines


def _not_used(cause: str) -> None:
    """One WARNING per cause: the compiled path is not used, ``rti`` flies instead."""
    if cause not in _WARNED:
        _WARNED.add(cause)
        log.warning("fastrti not used, rti flies the same problem instead: %s", cause)


def _compiler_errors(text: str, lines: int = 6) -> str:
    """The first error lines of a compiler's output (or its first lines), for the WARNING."""
    rows = [r for r in text.splitlines() if r.strip()]
    errs = [r for r in rows if "error" in r.lower()] or rows
    return "; ".join(errs[:lines])[:600]


def _run_compiler(cmd: list[str], timeout_s: float = 600.0) -> tuple[int, str, str]:
    """Run a compile in its own process group, registered so :func:`cancel_compiles` can kill
    it (with whatever it started); (return code, stdout, stderr)."""
    gen = _CANCELS[0]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    _RUNNING.add(proc)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        _kill(proc)
        proc.communicate()
        raise
    finally:
        _RUNNING.discard(proc)
    if _CANCELS[0] != gen:
        raise _Cancelled("compile cancelled: the daemon is stopping")
    return proc.returncode, out, err


def _kill(proc: subprocess.Popen[str]) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)


def cancel_compiles() -> int:
    """Kill every compile in progress: the daemon is stopping and will not wait for them (the
    compile is not remembered as failed; a later build compiles again).  Returns how many were
    killed.  The cache holds no partial file: a library is written to a temporary folder and
    renamed into place."""
    _CANCELS[0] += 1
    running = list(_RUNNING)
    for proc in running:
        _kill(proc)
    return len(running)


def prune_cache(folder: Path, keep: tuple[Path, ...] = (), max_libs: int = CACHE_MAX_LIBS,
                max_bytes: int = CACHE_MAX_BYTES) -> list[Path]:
    """Delete the least recently used libraries (by modification time, renewed on every load) of
    ``folder`` beyond ``max_libs`` files or ``max_bytes`` in all, with their build logs; never
    one in ``keep`` nor one loaded by this process.  Returns what was deleted.  (A library
    another process has loaded stays mapped after its file is removed.)"""
    try:
        libs = sorted(folder.glob("fr_*.so"), key=lambda q: q.stat().st_mtime, reverse=True)
    except OSError:
        return []
    protected = {str(q) for q in keep} | set(_LIBS)
    removed: list[Path] = []
    total = 0
    for k, lib in enumerate(libs):
        try:
            size = lib.stat().st_size
        except OSError:
            continue
        total += size
        if str(lib) in protected or (k < max_libs and total <= max_bytes):
            continue
        try:
            lib.unlink()
            lib.with_suffix(".log").unlink(missing_ok=True)
            removed.append(lib)
        except OSError:
            pass
    for tmp in folder.glob("tmp*"):  # the build folder of a process that exited mid-compile
        with contextlib.suppress(OSError):
            if tmp.is_dir() and time.time() - tmp.stat().st_mtime > 3600.0:
                shutil.rmtree(tmp, ignore_errors=True)
    if removed:
        log.info("fastrti cache %s: removed %d least recently used libraries", folder, len(removed))
    return removed


def _compile(src: str, not_used: Callable[[str], None] | None = None) -> ctypes.CDLL | None:
    """Load the library of ``src`` from the cache, compiling it first if needed; None (and one
    WARNING naming the cause, through ``not_used``: fastrti's by default) when the compiled path
    cannot be used.  The Kalman filter's C (:mod:`mavguide.control.estimation`) is built the same way."""
    if not_used is None:
        not_used = _not_used
    cc = compiler()
    if cc is None:
        want = os.environ.get("CC")
        not_used(f"$CC = {want!r} is not an executable" if want else "no C compiler (gcc or cc) on PATH")
        return None
    key = cache_key(src, cc)
    folder = cache_dir() / "fastrti"
    so = folder / f"fr_{key}.so"
    with _LOCK:
        lib = _LIBS.get(str(so))
        if lib is not None:
            return lib
        if key in _FAILED:  # remembered: the compiler is not run again for another N
            not_used(_FAILED[key])
            return None
        cause = ""
        try:
            if so.exists():
                try:
                    lib = ctypes.CDLL(str(so))
                    os.utime(so)  # recently used: pruned last
                except OSError as exc:  # a truncated or foreign file: build it again
                    log.warning("fastrti: cannot load the cached %s (%s); compiling it again", so, exc)
                    so.unlink(missing_ok=True)
            if lib is None:
                cause = _build_into(src, cc, folder, so)
                if not cause:
                    lib = ctypes.CDLL(str(so))
                    prune_cache(folder, keep=(so,))
        except OSError as exc:
            cause = f"cannot compile into or load from {folder}: {exc}"
        except _Cancelled:
            log.debug("fastrti compile cancelled")
            return None
        except subprocess.SubprocessError as exc:
            cause = f"{cc} did not finish: {exc}"
        if lib is None:
            _FAILED[key] = cause or "unknown failure"
            not_used(_FAILED[key])
            return None
        _LIBS[str(so)] = lib
        return lib


def _build_into(src: str, cc: str, folder: Path, so: Path) -> str:
    """Compile ``src`` with ``cc`` into ``so`` (atomically); "" on success, else why not (the
    compiler's output then kept in ``so`` with the suffix ``.log``)."""
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        c_file = Path(tmp) / "fr.c"
        c_file.write_text(src)
        out = Path(tmp) / "fr.so"
        cmd = [cc, *FLAGS, "-o", str(out), str(c_file), "-lm"]
        returncode, stdout, stderr = _run_compiler(cmd)
        if returncode != 0:
            log_file = so.with_suffix(".log")
            text = stderr or stdout
            try:
                log_file.write_text(f"$ {' '.join(cmd)}\n{text}")
                where = f"; the whole output is in {log_file}"
            except OSError:
                where = ""
            return f"{cc} failed (exit {returncode}): {_compiler_errors(text)}{where}"
        os.replace(out, so)  # atomic: another process may compile the same key
    return ""


class FastRtiStep:
    """The compiled RTI step for one horizon ``n``: ``step(inp) -> out`` like the ``rti`` fast
    Function (inp = [x̂₀, p, w₀], out = [w*, f(w*), extras]), with the QP's outcome in ``qp``
    = (status, iterations, ok).  Keeps the active-set warm start between calls."""

    def __init__(self, lib: ctypes.CDLL, n: int, n_params: int, dt_s: float, lay: Layout,
                 n_extras: int, certified: bool, rate_max: float | None = None) -> None:
        self.n = n
        self.layout = lay
        #: progress timing (9 states, 5 inputs): the rate's box top; None for the clock
        self.rate_max = rate_max
        self._n_extras = n_extras
        self._certified = certified
        self.lib = lib
        self._n_params = n_params
        self._dt = dt_s
        fn = lib.fr_solve
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int,
                       ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        for name in ("fr_ndwork", "fr_nws", "fr_nin", "fr_nout"):
            getattr(lib, name).argtypes = [ctypes.c_int]
        self._fn = fn
        self._in = np.zeros(lib.fr_nin(n))
        self._out = np.zeros(lib.fr_nout(n))
        self._dwork = np.zeros(lib.fr_ndwork(n))
        self._iwork = np.zeros(max(1, lib.fr_niwork()), dtype=np.int32)
        self._ws = np.zeros(lib.fr_nws(n), dtype=np.int32)
        self._info = np.zeros(2, dtype=np.int32)
        self._ptr = [a.ctypes.data for a in (self._in, self._out, self._ws, self._dwork, self._iwork,
                                             self._info)]
        self._t_last: float | None = None
        self._lock = threading.Lock()
        self.qp: tuple[str, int, bool] = ("fastrti", 0, False)

    @property
    def working_set(self) -> NDArray[np.int32]:
        """The current active set: (n, 4) in {−1, 0, 1} (at −u_max, free, at u_max) and the row's
        state (0 inactive, 1 active, 2 saturated with slack) — a copy."""
        return self._ws.copy()

    def _solve(self) -> None:
        """The C call on the input buffer (filled by the caller); sets ``qp``.  The caller holds
        ``_lock``: ctypes releases the GIL during the call, and the buffers are this object's."""
        t = float(self._in[self.layout.nx])
        if self._t_last is None or not self.qp[2]:
            shift = -1
        elif self.rate_max is not None:  # p[0] is τ, not wall time: consecutive ticks (Nmpc.initial_guess)
            shift = 1
        else:
            shift = round((t - self._t_last) / self._dt)
        pin, pout, pws, pd, piw, pinfo = self._ptr
        status = self._fn(self.n, pin, pout, pws, shift, pd, piw, pinfo)
        self.qp = (STATUS.get(status, f"qp_status_{status}"), int(self._info[1]), status == 0)
        self._t_last = t

    def __call__(self, inp: NDArray[np.float64]) -> NDArray[np.float64]:
        """Solve the tick from inp = [x̂₀, p, w₀, λ] (λ the certificate row's multiplier of the
        previous tick, weighting its curvature in the Hessian); returns a fresh array (the buffers are reused
        by the next call)."""
        with self._lock:
            self._in[:] = inp
            self._solve()
            return self._out.copy()


    def solve_plan(self, x0: NDArray[np.float64], p: NDArray[np.float64], w0: NDArray[np.float64],
                   t_s: float, multiplier: float = 0.0) -> Plan:
        """The whole tick of :meth:`Nmpc.solve` for this path: the QP step, the certificate (and,
        in the ``"discrete"`` mode, û₀ projected toward sat h(x) with x̂₁ following) and the (7e)
        value, all in the one C call; the outcome comes from the QP's status.  ``p`` is the
        parameter vector of :meth:`Nmpc.solve`, ``w0`` its initial guess and ``multiplier`` the
        previous plan's certificate multiplier (the returned plan carries this tick's)."""

        n, lay = self.n, self.layout
        with self._lock:
            k0, k1 = lay.nx, lay.nx + p.size
            self._in[0:k0], self._in[k0:k1], self._in[k1:-1], self._in[-1] = x0, p, w0, multiplier
            self._solve()
            out = self._out.copy()
            status, iters, ok = self.qp
        if not ok:
            return Plan(status=status, success=False, u=np.full((n, NU), np.nan),
                        x=np.tile(x0[0:NX], (n + 1, 1)), t_s=t_s, horizon=n, iterations=iters,
                        solve_s=float("nan"), slack=float("nan"), contraction=float("nan"), cost=float("nan"))
        nw = lay.nw
        xf, uf, slack = lay.unpack(out[0:nw])
        x, u = xf[:, 0:NX].copy(), uf[:, 0:NU].copy()
        extra: dict[str, Any] = {}
        if self.rate_max is not None:
            taus = xf[:, NX].copy()
            taus[0] = t_s  # pinned
            extra = {"progress_s": taus, "rate": np.clip(uf[:, NU], 0.0, self.rate_max)}
        k = nw + 1
        e = out[k: k + self._n_extras]
        con, bound, v1, v0, v1h, scale, mult = out[k + self._n_extras: k + self._n_extras + 7]
        cert = bs.Certificate(bound=float(bound), v1=float(v1), v0=float(v0), v1_h=float(v1h),
                              scale=float(scale))
        return Plan(status=status, success=True, u=u, x=x, t_s=t_s, horizon=n, iterations=iters,
                    solve_s=float("nan"), slack=max(slack, 0.0), contraction=float(con), cost=float(out[nw]),
                    xr0=e[0:NX], acc0=e[NX: NX + NU], xr1=e[NX + NU: 2 * NX + NU], acc1=e[2 * NX + NU:],
                    certificate=cert, multiplier=float(mult), **extra)


def build(nmpc: Nmpc, n: int, lay: Layout, extras: Callable[[Any], Any]) -> FastRtiStep | None:
    """The compiled step of ``nmpc`` for horizon ``n`` (layout ``lay``), or None when this path
    cannot serve the problem (no C compiler, a build error, an NLP that does not split by stage)."""
    gen = getattr(nmpc, "_fastrti_src", None)
    if gen is None:
        gen = generate_source(nmpc, extras) or ("", {})
        nmpc._fastrti_src = gen  # type: ignore[attr-defined]
    src, facts = gen
    if not src:
        _not_used("this problem's NLP does not split by stage (see mavguide.control.fastrti)")
        return None
    lib = _compile(src)
    if lib is None:
        return None
    step = FastRtiStep(lib, n, nmpc.n_params, nmpc.ctrl.dt_s, lay, facts["FR_NOUT"] - 1,
                       bool(facts["FR_PROJECT"]),
                       rate_max=nmpc.rate_max if getattr(nmpc, "progress", False) else None)
    if step._out.size != lay.nw + facts["FR_NOUT"] + 7 or facts["FR_NOUT"] - 1 != 2 * (NX + NU):
        _not_used("the compiled library's buffer sizes do not match the problem (a bug: please report)")
        return None
    return step

"""Command line: ``mavguide`` (the daemon), ``mavguide scenario|check|bench|demo|identify|sweep|tune``.

The only module that configures logging handlers.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from mavguide.config import find_config
from mavguide.errors import MavguideError

log = logging.getLogger("mavguide")

#: subcommand -> handler name; the daemon itself is ``mavguide [--udp ...]`` without one
SUBCOMMANDS = ("scenario", "check", "bench", "demo", "identify", "sweep", "tune", "evaluate", "replay")


def _setup_logging(verbose: int) -> None:
    """INFO by default (engage, failsafes, overruns); -v: DEBUG (per-tick detail)."""
    fmt = "%(asctime)s %(levelname)s %(name)s: %(message)s"
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format=fmt)


def _cmd_scenario(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="mavguide scenario", description="Run a section-5 scenario in-process.")
    ap.add_argument("name", nargs="?", help="scenario name (circle, sinusoid-wind, obstacle, gap)")
    ap.add_argument("--config", help="a scenario TOML file instead of a name")
    ap.add_argument("--out", default=None, help="output directory (default out/NAME)")
    ap.add_argument("--duration", type=float, default=None, help="override reference.duration_s (s)")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    ap.add_argument("-v", "--verbose", action="count", default=0)
    a = ap.parse_args(argv)
    _setup_logging(a.verbose)
    if not a.name and not a.config:
        ap.error("give a scenario name or --config FILE")
    from mavguide_sim.scenarios import format_table, run_scenario

    path = find_config(a.config or a.name)
    out = Path(a.out) if a.out else Path("out") / path.stem
    summary = run_scenario(path, out, duration_s=a.duration, plots=not a.no_plots)
    print(format_table(summary))
    print(f"wrote {out}/summary.json, {out}/trace.csv" + ("" if a.no_plots else " and PNG figures"))
    return 0


def _cmd_check(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="mavguide check",
                                 description="Validate a config; print problem size and Theorem 4.3 bound.")
    ap.add_argument("--config", required=True)
    a = ap.parse_args(argv)
    from mavguide.app.check import check_report

    print(check_report(find_config(a.config)))
    return 0


def _cmd_evaluate(argv: Sequence[str]) -> int:
    """Flight-quality evaluations over a simulated link (:mod:`mavguide.app.evaluate`)."""
    from mavguide.app import evaluate

    return int(evaluate.main(list(argv)))


def _cmd_replay(argv: Sequence[str]) -> int:
    """Replay a daemon flight's logs into a new loop (:mod:`mavguide.app.replay`)."""
    from mavguide.app import replay

    return replay.main(list(argv))


def _cmd_bench(argv: Sequence[str]) -> int:
    """The solve-time benchmark (:mod:`mavguide.app.bench`)."""
    from mavguide.app import bench

    return int(bench.main(list(argv)))


def _cmd_sweep(argv: Sequence[str]) -> int:
    """Many in-process scenario runs over drawn variations (:mod:`mavguide.app.sweep`)."""
    from mavguide.app import sweep

    return sweep.main(argv)


def _cmd_tune(argv: Sequence[str]) -> int:
    """Choose weights by minimising a sweep objective with Optuna (:mod:`mavguide.app.tune`)."""
    from mavguide.app import tune

    return tune.main(argv)


def _hostport(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port) for argparse."""
    host, sep, port_s = text.rpartition(":")
    if not sep or not host or not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port_s)


def _device_baud(text: str) -> tuple[str, int]:
    """``DEVICE[:BAUD]`` -> (device, baud) for argparse (57600 when no baud is given)."""
    dev, sep, baud_s = text.rpartition(":")
    if not sep:
        return text, 57600
    if not dev or not baud_s.isdigit() or int(baud_s) <= 0:
        raise argparse.ArgumentTypeError(f"expected DEVICE[:BAUD], got {text!r}")
    return dev, int(baud_s)


def _daemon_parser(prog: str = "mavguide") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=prog,
        description="Offboard NMPC guidance over MAVLink: reads LOCAL_POSITION_NED and ATTITUDE, streams "
                    "SET_POSITION_TARGET_LOCAL_NED velocity + yaw-rate setpoints. Subcommands: "
                    + ", ".join(SUBCOMMANDS) + " (mavguide SUBCOMMAND -h).",
    )
    ap.add_argument("--udp", type=_hostport, default=("0.0.0.0", 14540), metavar="HOST:PORT",
                    help="local UDP address to listen on; replies go to the address the vehicle talks from "
                         "(default 0.0.0.0:14540, PX4 SITL's offboard port)")
    ap.add_argument("--udp-out", type=_hostport, default=None, metavar="HOST:PORT",
                    help="send to this fixed address instead (ArduPilot / MAVProxy --out)")
    ap.add_argument("--config", default="default",
                    help="config TOML file or name (default configs/default.toml)")
    ap.add_argument("--system-id", type=int, default=None,
                    help="the vehicle's system id (default: the first autopilot heartbeat decides)")
    ap.add_argument("--engage", choices=("pilot", "auto"), default="pilot",
                    help="pilot: guide once the pilot selects OFFBOARD/GUIDED; auto: arm, take off "
                         "(ArduCopter) and request the mode ourselves (simulator, tests)")
    ap.add_argument("--log-dir", type=Path, default=None,
                    help="write flight.tlog, guidance.csv, summary.json and flight.png here")
    ap.add_argument("--exit-after-finish", type=float, default=None, metavar="S",
                    help="exit this many seconds after the end of the trajectory (code 0) or after a "
                         "failsafe ended the flight: takeover, lost, reboot, refused (code 3) "
                         "(default: keep running)")
    ap.add_argument("--serial", type=_device_baud, default=None, metavar="DEVICE[:BAUD]",
                    help="talk to the flight controller over this serial device instead of UDP "
                         "(e.g. /dev/ttyAMA0:921600; default baud 57600; needs pyserial)")
    ap.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                    help="MAVLink 2 signing key file (64 hex characters, or a passphrase as MAVProxy's "
                         "'signing setup'): sign everything sent, refuse unsigned vehicle traffic")
    ap.add_argument("--params-file", type=Path, default=None, metavar="FILE",
                    help="where a ground station's parameter save (MG_SAVE = 1, MAV_CMD_PREFLIGHT_STORAGE) "
                         "writes the changed values as TOML (default LOG_DIR/params.toml; without "
                         "either a save is refused)")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="debug detail (per tick)")
    return ap


def _signing_key(path: Path | None) -> bytes | None:
    if path is None:
        return None
    from mavguide.link.signing import key_from_text

    try:
        return key_from_text(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise MavguideError(f"--signing-key {path}: {exc}") from None


def _service_options(a: argparse.Namespace, label: str = "daemon") -> Any:
    from mavguide.app.service import ServiceOptions

    if a.system_id is not None and not 1 <= a.system_id <= 255:
        raise MavguideError(f"--system-id {a.system_id} out of range 1..255")
    return ServiceOptions(listen=a.udp, udp_out=a.udp_out, engage=a.engage, system_id=a.system_id,
                          log_dir=a.log_dir, exit_after_finish_s=a.exit_after_finish, label=label,
                          signing_key=_signing_key(a.signing_key), serial=a.serial,
                          params_file=a.params_file or (a.log_dir / "params.toml" if a.log_dir else None))


def _cmd_daemon(argv: Sequence[str]) -> int:
    a = _daemon_parser().parse_args(argv)
    _setup_logging(a.verbose)
    from mavguide.app.service import run
    from mavguide.config import load

    cfg = load(find_config(a.config))
    extra = run(cfg, _service_options(a))
    _exit_now(3 if str(extra.get("exit_reason", "")).startswith("flight ended") else 0)


def _exit_now(code: int) -> NoReturn:
    """The daemon's last step: flush the logs and the streams and leave without the interpreter's
    teardown, which frees the CasADi solvers of every horizon (0.5-1 s on a loaded 2-core
    machine) and would hold a Ctrl-C past its 1 s.  Everything the daemon writes (tlog, csv,
    summary.json) is closed by then; the solver thread is a daemon thread."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def progress_line(st: Any, law: str = "nmpc") -> str:
    """The demo's one-line progress display of a tick (a :class:`~mavguide.link.loop.TickStatus`):
    wall time, phase, reference time, horizon N (``-`` under ``controller.law = "lbsc"``: the
    baseline has none), solve wait, position error (m), ``h(x)`` on a fallback tick."""
    ref = f"t_ref {st.t_ref_s:6.1f} s" if st.t_ref_s == st.t_ref_s else "t_ref    -  "
    err = f"err {st.pos_err_m:6.3f} m" if st.pos_err_m == st.pos_err_m else "err     -  "
    ms = f"solve {st.solve_ms:5.1f} ms" if st.solve_ms == st.solve_ms else "solve    -    "
    n = "N   -" if law == "lbsc" else f"N {st.horizon:3d}"
    return (f"{st.t_wall_s:6.1f} s  {st.phase:<9} {ref}  {n}  {ms}  {err}"
            f"{'  h(x)' if st.fallback else '      '}")


def _cmd_demo(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="mavguide demo",
        description="Start mavguide-sim on loopback, fly a scenario with the daemon (--engage auto), "
                    "write the logs, plot and summary.")
    ap.add_argument("--scenario", default="circle", help="scenario name or config file (default circle)")
    ap.add_argument("--out", type=Path, default=None, help="output directory (default out/demo-NAME)")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4", help="simulated autopilot")
    ap.add_argument("--duration", type=float, default=None, help="override reference.duration_s (s)")
    ap.add_argument("-v", "--verbose", action="count", default=0)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if a.verbose == 0 else logging.INFO - 10 * (a.verbose - 1),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    import asyncio
    import dataclasses
    import os
    import signal
    import socket
    import subprocess

    from mavguide.app.service import ServiceOptions, TickStatus, run_on_loop, serve
    from mavguide.config import load

    path = find_config(a.scenario)
    cfg = load(path)
    if a.duration is not None:
        if not a.duration > 0:
            raise MavguideError("--duration must be > 0")
        cfg = dataclasses.replace(cfg, reference=dataclasses.replace(cfg.reference, duration_s=a.duration))
    if cfg.reference.origin == "absolute":
        # a scenario's path and obstacles are given in the frame of its start x0, and a vehicle's
        # local frame is not that (its EKF origin is elsewhere; mavguide-sim models that): fly
        # them in the frame in which the engage point is x0 (engaged after the takeoff climb)
        x0 = cfg.truth.initial_state
        climb = cfg.service.takeoff_alt_m  # both stacks climb this far before guidance starts
        cfg = dataclasses.replace(cfg, reference=dataclasses.replace(
            cfg.reference, origin="engage", engage_point_m=(x0[0], x0[1], x0[2] + climb)))
    out = a.out or Path("out") / f"demo-{path.stem}"
    out.mkdir(parents=True, exist_ok=True)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    opts = ServiceOptions(listen=("127.0.0.1", port), engage="auto", log_dir=out, exit_after_finish_s=1.0,
                          label=f"demo {path.stem} ({a.autopilot})")
    last = [0.0]

    def progress(st: TickStatus) -> None:
        if st.t_wall_s - last[0] < 0.2:
            return
        last[0] = st.t_wall_s
        sys.stdout.write("\r" + progress_line(st, cfg.controller.law))
        sys.stdout.flush()

    sim_cmd = [sys.executable, "-m", "mavguide_sim", "--udp", f"127.0.0.1:{port}", "--config", str(path),
               "--autopilot", a.autopilot, "--log", str(out / "truth.csv")]

    async def fly() -> dict[str, Any]:
        stop = asyncio.Event()
        task = asyncio.create_task(serve(cfg, opts, progress=progress, stop_event=stop))
        await asyncio.sleep(0.3)  # the daemon listens before the vehicle starts talking
        with (out / "sim.log").open("w") as sim_log:
            sim = await asyncio.create_subprocess_exec(
                *sim_cmd, stdout=subprocess.DEVNULL, stderr=sim_log,
                env={**os.environ, "PYTHONUNBUFFERED": "1"})
            try:
                while not task.done():
                    if sim.returncode is not None:
                        log.error("mavguide-sim exited (code %s); see %s", sim.returncode, out / "sim.log")
                        stop.set()
                    await asyncio.wait({task}, timeout=0.5)
                return task.result()
            finally:
                if sim.returncode is None:
                    sim.send_signal(signal.SIGINT)
                    try:
                        await asyncio.wait_for(sim.wait(), timeout=3.0)
                    except TimeoutError:
                        sim.kill()
                        await sim.wait()

    extra = run_on_loop(cfg, fly())
    sys.stdout.write("\n")
    summary = json.loads((out / "summary.json").read_text())
    run = summary["runs"][0]
    print(f"demo {path.stem} on simulated {a.autopilot}: final phase {extra.get('final_phase')}, "
          f"{run['steps']} guided ticks")
    for key in ("rmse_pos_m", "rmse_yaw_rad", "final_pos_err_m", "max_abs_u", "fallback_steps",
                "solve_ms_p50", "solve_ms_p99", "horizon_min", "horizon_max"):
        print(f"  {key:<16} {run.get(key)}")
    print(f"wrote {out}/flight.tlog, guidance.csv, summary.json, flight.png, truth.csv")
    return 0 if run["steps"] > 0 else 1


def _cmd_identify(argv: Sequence[str]) -> int:
    """``mavguide identify``: the offline form (logs) or the identification flight (``--udp``)."""
    ap = argparse.ArgumentParser(
        prog="mavguide identify",
        description="Identify the per-axis first-order model (K, τ) and input delay. Offline: from "
                    "flight logs (.tlog, guidance.csv, PX4 .ulg, or a daemon log directory). Flight: "
                    "--udp HOST:PORT --config FILE flies steps and a chirp per axis inside identify.box_m "
                    "of the engage point with every daemon failsafe in force, then fits its own log.")
    ap.add_argument("logs", nargs="*", help="log files or daemon log directories (offline form)")
    ap.add_argument("--out", type=Path, required=True, help="output directory (report, model.toml, PNGs)")
    ap.add_argument("--axes", default="x,y,z,yaw", help="axes to identify (default x,y,z,yaw)")
    ap.add_argument("--window", default=None, metavar="START:END",
                    help="use only this time window, seconds from the start of each log")
    ap.add_argument("--write-config", type=Path, default=None, metavar="FILE",
                    help="merge the identified [model] gain and tau_s into this config file")
    ap.add_argument("--system-id", type=int, default=None, help="the vehicle, when a log holds several")
    ap.add_argument("--udp", type=_hostport, default=None, metavar="HOST:PORT",
                    help="identification flight: local UDP address to listen on (as the daemon)")
    ap.add_argument("--udp-out", type=_hostport, default=None, metavar="HOST:PORT",
                    help="identification flight: send to this fixed address instead")
    ap.add_argument("--config", default=None, help="identification flight: the daemon's config file or name")
    ap.add_argument("--engage", choices=("pilot", "auto"), default="pilot",
                    help="identification flight: as the daemon's --engage")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    ap.add_argument("-v", "--verbose", action="count", default=0)
    a = ap.parse_args(argv)
    _setup_logging(a.verbose)
    from mavguide.app import identify as ident

    axes = ident.parse_axes(a.axes)
    window = ident.parse_window(a.window) if a.window else None
    if a.system_id is not None and not 1 <= a.system_id <= 255:
        raise MavguideError(f"--system-id {a.system_id} out of range 1..255")
    if a.udp is not None:
        if a.logs:
            ap.error("give either LOG files or --udp, not both")
        if a.config is None:
            ap.error("the identification flight needs --config FILE")
        from mavguide.config import load

        cfg = load(find_config(a.config))
        report = ident.run_flight(cfg, a.out, listen=a.udp, udp_out=a.udp_out, engage=a.engage,
                                  system_id=a.system_id, axes=axes, write_config=a.write_config,
                                  plots=not a.no_plots)
    else:
        if not a.logs:
            ap.error("give LOG files (offline form) or --udp HOST:PORT --config FILE (flight form)")
        cfg = None
        if a.config is not None:
            from mavguide.config import load

            cfg = load(find_config(a.config))
        report = ident.run_offline(a.logs, a.out, axes=axes, window_s=window, write_config=a.write_config,
                                   system_id=a.system_id, cfg=cfg, plots=not a.no_plots)
    print(ident.report_text(report), end="")
    print((a.out / "model.toml").read_text(), end="")
    print(f"wrote {a.out}/model.toml, identify.json, identify.txt"
          + ("" if a.no_plots else " and identify_AXIS.png"))
    return 0 if not report.errors else 1


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mavguide`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    cmd = {"scenario": _cmd_scenario, "check": _cmd_check, "bench": _cmd_bench, "demo": _cmd_demo,
           "identify": _cmd_identify, "sweep": _cmd_sweep, "tune": _cmd_tune, "evaluate": _cmd_evaluate,
           "replay": _cmd_replay}
    assert set(cmd) == set(SUBCOMMANDS)
    try:
        if args and args[0] in cmd:
            return cmd[args[0]](args[1:])
        if args and not args[0].startswith("-"):
            # the daemon takes options only: a bare word is a mistyped subcommand, never daemon flags
            import difflib

            close = difflib.get_close_matches(args[0], SUBCOMMANDS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise MavguideError(f"unknown subcommand {args[0]!r}{hint}; known: {', '.join(SUBCOMMANDS)}; "
                                "the daemon itself is `mavguide --udp HOST:PORT ...`")
        return _cmd_daemon(args)
    except MavguideError as exc:
        print(f"mavguide: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

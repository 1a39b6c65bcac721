"""``mavguide-sim``: a PX4- or ArduCopter-flavoured MAVLink multicopter over UDP.

Usage::

    mavguide-sim [--udp HOST:PORT | --listen HOST:PORT] [--autopilot px4|ardupilot]
                 [--config FILE] [--system-id N] [--seed N] [--log FILE] [-v]

``--udp`` (default 127.0.0.1:14540, where PX4 SITL sends its offboard link) streams to that
address from an ephemeral port and answers whoever talks to it; ``--listen`` binds HOST:PORT
and streams to whoever talks to it.  One start line goes to stdout::

    mavguide-sim: px4 system 1 on udp 127.0.0.1:41234 -> 127.0.0.1:14540

Logs go to stderr.  Ctrl-C / SIGTERM stop it cleanly (exit code 0).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from mavguide.config import Config, load
from mavguide.errors import MavguideError
from mavguide.link.codec import MavlinkCodec
from mavguide.link.signing import enable_signing, key_from_text
from mavguide_sim.server import SimServer, TruthLog, parse_hostport, serve
from mavguide_sim.simulation import Simulation

log = logging.getLogger("sim")

DEFAULT_UDP = "127.0.0.1:14540"


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser (documented in the README's simulator section)."""
    p = argparse.ArgumentParser(
        prog="mavguide-sim",
        description="Simulated MAVLink multicopter (PX4 or ArduCopter flavour) over UDP, in real time.",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument("--udp", metavar="HOST:PORT", help=f"stream to HOST:PORT (default {DEFAULT_UDP})")
    where.add_argument("--listen", metavar="HOST:PORT", help="bind HOST:PORT and answer whoever talks to it")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), help="flavour (default: [sim] autopilot)")
    p.add_argument("--config", metavar="FILE", help="mavguide TOML; reads [sim], [truth] and [model]")
    p.add_argument("--system-id", type=int, default=1, metavar="N", help="MAVLink system id (default 1)")
    p.add_argument("--seed", type=int, metavar="N", help="noise seed (default: [truth] seed)")
    p.add_argument("--log", metavar="FILE", help="write the truth trajectory as CSV")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key file (default: [sim] signing_key_file); refuse unsigned input")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    return p


def _config(args: argparse.Namespace) -> Config:
    cfg = load(args.config) if args.config else Config()
    if args.autopilot:
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, autopilot=args.autopilot))
    if args.signing_key:
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, signing_key_file=args.signing_key))
    if args.seed is not None:
        if args.seed < 0:
            raise MavguideError("--seed must be >= 0")
        cfg = dataclasses.replace(cfg, truth=dataclasses.replace(cfg.truth, seed=args.seed))
    return cfg


def _signing_key(cfg: Config) -> bytes | None:
    """The signing key of ``[sim] signing_key_file``; MavguideError naming the file if unusable."""
    path = cfg.sim.signing_key_file
    if not path:
        return None
    try:
        return key_from_text(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise MavguideError(f"signing key file {path}: {exc}") from None


async def _main(args: argparse.Namespace, cfg: Config, key: bytes | None) -> None:
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, task.cancel)
    if args.listen:
        bind, target = parse_hostport(args.listen), None
    else:
        target = parse_hostport(args.udp or DEFAULT_UDP)
        bind = SimServer.default_bind(target)
    truth_log = TruthLog(args.log) if args.log else None
    codec = MavlinkCodec(args.system_id, 1)
    if key is not None:
        enable_signing(codec.mav, key, unix_time_s=time.time())

    def factory(now: float) -> Simulation:
        return Simulation(cfg, system_id=args.system_id, now=now, on_row=truth_log)

    def started(server: SimServer) -> None:
        host, port = server.local_address
        dest = f"{target[0]}:{target[1]}" if target else "(whoever talks to it)"
        sys.stdout.write(
            f"mavguide-sim: {cfg.sim.autopilot} system {args.system_id} on udp {host}:{port} -> {dest}\n"
        )
        sys.stdout.flush()

    try:
        await serve(factory, codec, bind=bind, target=target, on_started=started)
    finally:
        if truth_log is not None:
            truth_log.close()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mavguide-sim``; returns the exit code."""
    args = build_parser().parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    fmt = "%(asctime)s %(levelname)s %(name)s: %(message)s"
    logging.basicConfig(level=level, stream=sys.stderr, format=fmt)
    if not 1 <= args.system_id <= 255:
        log.error("--system-id must be in 1..255")
        return 2
    try:
        cfg = _config(args)
        key = _signing_key(cfg)
        if args.listen:
            parse_hostport(args.listen)
        else:
            parse_hostport(args.udp or DEFAULT_UDP)
    except (MavguideError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    try:
        asyncio.run(_main(args, cfg, key))
    except asyncio.CancelledError:
        pass  # SIGINT / SIGTERM
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        log.error("cannot open the UDP socket: %s", exc)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

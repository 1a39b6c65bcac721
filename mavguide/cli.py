"""Command line: ``mavguide`` (the daemon), ``mavguide scenario|check|bench|demo``.

The only module that configures logging handlers.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from mavguide.errors import MavguideError

log = logging.getLogger("mavguide")

SUBCOMMANDS = ("scenario", "check", "bench", "demo")
REPO_CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def find_config(name_or_path: str) -> Path:
    """A scenario name (``circle``) -> ``configs/circle.toml``; a path is returned as is."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    for base in (Path.cwd() / "configs", REPO_CONFIGS):
        cand = base / f"{name_or_path}.toml"
        if cand.exists():
            return cand
    known = sorted(q.stem for q in REPO_CONFIGS.glob("*.toml")) if REPO_CONFIGS.exists() else []
    raise MavguideError(f"no scenario or config named {name_or_path!r}; known: {', '.join(known)}")


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING - 10 * verbose if verbose else logging.INFO
    logging.basicConfig(level=max(level, logging.DEBUG), format="%(asctime)s %(levelname)s %(name)s: %(message)s")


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
    from sim.scenarios import format_table, run_scenario

    path = find_config(a.config or a.name)
    out = Path(a.out) if a.out else Path("out") / path.stem
    summary = run_scenario(path, out, duration_s=a.duration, plots=not a.no_plots)
    print(format_table(summary))
    print(f"wrote {out}/summary.json, {out}/trace.csv" + ("" if a.no_plots else " and PNG figures"))
    return 0


def _cmd_check(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="mavguide check",
                                 description="Validate a config; print problem size and the Theorem 4.3 bound.")
    ap.add_argument("--config", required=True)
    a = ap.parse_args(argv)
    from mavguide.checks import check_report

    print(check_report(find_config(a.config)))
    return 0


def _cmd_bench(argv: Sequence[str]) -> int:
    """Run ``benchmarks/solve_time.py`` of the checkout (not installed as a package)."""
    import importlib.util

    path = REPO_CONFIGS.parent / "benchmarks" / "solve_time.py"
    spec = importlib.util.spec_from_file_location("mavguide_bench", path)
    if spec is None or spec.loader is None or not path.exists():
        raise MavguideError(f"benchmark not found at {path} (run from a source checkout)")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return int(mod.main(list(argv)))


def _cmd_demo(argv: Sequence[str]) -> int:
    raise MavguideError("mavguide demo is not implemented yet (daemon issue)")


def _cmd_daemon(argv: Sequence[str]) -> int:
    raise MavguideError("the daemon is not implemented yet (daemon issue); try 'mavguide scenario circle'")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mavguide`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    cmd = {"scenario": _cmd_scenario, "check": _cmd_check, "bench": _cmd_bench, "demo": _cmd_demo}
    try:
        if args and args[0] in cmd:
            return cmd[args[0]](args[1:])
        return _cmd_daemon(args)
    except MavguideError as exc:
        print(f"mavguide: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

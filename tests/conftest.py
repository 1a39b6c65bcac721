"""How the suite splits over two pytest-xdist workers (``pytest -n 2 --dist loadgroup``).

- Every test of ``tests/integration`` (real programs on loopback UDP, on the wall clock) is in the
  one ``xdist_group`` ``"realtime"``: one worker flies them one after the other, so two real-time
  flights never run at once and starve each other; the other worker takes the unit tests beside
  them.  A test (or module) that names its own ``xdist_group`` keeps it.
- Except the integration modules of :data:`OFF_THE_CLOCK`: real programs, but no wall-clock peer
  and one core at most (``test_wheel.py`` builds and installs the wheel and runs the shipped
  commands in-process, no flight), so they run beside the real-time flights as a unit test does;
  one group per module (its module-scoped fixture computed once).
- The modules that import ``tests/flights_cache.py`` (flights flown once per process and shared
  between modules) are one group, ``"flights-cache"``, so that they share them on one worker.
- A unit test that uses a module-scoped fixture of its module (a shared flight) is grouped with
  the rest of its module, so that one worker computes the fixture once; every other unit test is a
  work unit of its own.

Without ``-n`` (one process, the README's command today) the groups change nothing.
"""

from __future__ import annotations

from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
REALTIME_GROUP = "realtime"
FLIGHTS_CACHE_GROUP = "flights-cache"  # flights_cache.GROUP (not imported here: no solver imports)
#: integration modules outside the real-time group (see the module docstring)
OFF_THE_CLOCK = frozenset({"test_wheel.py"})


def _imports_the_flights_cache(item: pytest.Item) -> bool:
    module = getattr(item, "module", None)
    return module is not None and any(
        getattr(v, "__name__", None) == "flights_cache" or getattr(v, "__module__", None) == "flights_cache"
        for v in vars(module).values())


def _uses_a_module_fixture(item: pytest.Item) -> bool:
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return False
    module_id = item.nodeid.split("::", 1)[0]
    return any(defs and defs[-1].scope != "function" and defs[-1].baseid == module_id
               for defs in info.name2fixturedefs.values())


def pytest_configure(config: pytest.Config) -> None:
    # xdist registers its mark; without xdist installed the groups are still known marks
    config.addinivalue_line("markers", "xdist_group(name): tests that one pytest-xdist worker runs")


@pytest.hookimpl(tryfirst=True)  # before xdist's worker reads the marks (xdist/remote.py)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("xdist_group") is not None:
            continue
        if TESTS / "integration" in Path(item.path).parents and Path(item.path).name in OFF_THE_CLOCK:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
        elif TESTS / "integration" in Path(item.path).parents:
            item.add_marker(pytest.mark.xdist_group(REALTIME_GROUP))
        elif _imports_the_flights_cache(item):
            item.add_marker(pytest.mark.xdist_group(FLIGHTS_CACHE_GROUP))
        elif _uses_a_module_fixture(item):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))

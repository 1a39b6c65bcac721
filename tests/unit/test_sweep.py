"""mavguide sweep / tune in this process: sweep files, draws, failing draws and their reproduction."""

from __future__ import annotations

import csv
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sim_pair import NMPC_LBSC_VARIANTS

from mavguide import config
from mavguide.app import sweep as sw
from mavguide.app import sweep_exec as se
from mavguide.app import sweep_report as sr
from mavguide.app import tune as tu
from mavguide.config import ConfigError
from mavguide.errors import MavguideError
from mavguide_sim.scenarios import run_scenario

HEAD = '[sweep]\nbase = "circle"\ndraws = 2\nduration_s = 1.0\n'


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(("text", "needles"), [
    ("[sweep]\ndraws = 2\n", ["sweep.bases", "exactly one"]),
    ('[sweep]\nbase = "nowhere"\n', ["sweep.bases[0]", "no scenario or config named 'nowhere'"]),
    (HEAD + "colour = 1\n", ["sweep.colour", "unknown key"]),
    ('[sweep]\nbase = "circle"\ndraws = 0\n', ["sweep.draws", ">= 1"]),
    (HEAD + '[sweep.random]\n"truth.gain_factor" = { dist = "gauss", low = 1, high = 2 }\n',
     ["sweep.random.truth.gain_factor.dist", "'uniform', 'normal', 'log-uniform', 'choice'"]),
    (HEAD + '[sweep.random]\n"truth.gain_factor" = { dist = "uniform", low = 2, high = 1 }\n',
     ["truth.gain_factor.low", "must be <= high"]),
    (HEAD + '[sweep.random]\n"truth.gain_factor" = { dist = "normal", mean = 1 }\n',
     ["truth.gain_factor.std", "required"]),
    (HEAD + '[sweep.random]\n"truth.noise.pos_m" = { dist = "log-uniform", low = 0, high = 1 }\n',
     ["truth.noise.pos_m.low", "> 0"]),
    # the config's own messages: the dotted key and its allowed range
    (HEAD + '[sweep.grid]\n"truth.gain_factor" = [1.0, -0.5]\n',
     ["key 'truth.gain_factor'", "out of range", "> 0 and <= 10"]),
    (HEAD + '[sweep.grid]\n"controller.horizn" = [3]\n', ["controller.horizn", "unknown key"]),
    (HEAD + '[sweep.grid]\n"controller.solver" = ["rti", "fast"]\n', ["controller.solver", "'ipopt'"]),
    (HEAD + '[sweep.random]\n"truth.tau_s" = { dist = "uniform", low = 0.5, high = 1.5 }\n',
     ["key 'truth.tau_s'", "expected an array"]),
    (HEAD + '[[sweep.variants]]\nname = "a"\nrun = { controler = "lbsc" }\n',
     ["sweep.variants[0].run.controler"]),
    (HEAD + '[[sweep.variants]]\nname = "a"\n[[sweep.variants]]\nname = "a"\n', ["same name"]),
    ("[sweep\n", ["not valid TOML"]),
])
def test_bad_sweep_files_name_file_key_and_range(tmp_path: Path, text: str, needles: list[str]) -> None:
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        sw.load_sweep(p)
    msg = str(ei.value)
    assert str(p) in msg
    for n in needles:
        assert n in msg, msg


def test_draws_per_axis_scaled_and_shared_by_variants_and_bases(tmp_path: Path) -> None:
    p = _write(tmp_path, """
[sweep]
bases = ["circle", "obstacle"]
draws = 40
seed = 3
[sweep.random]
"truth.tau_s" = { dist = "uniform", low = 0.6, high = 1.4, scale = "model.tau_s" }
"truth.gain_factor" = { dist = "normal", mean = 1.0, std = 0.1 }
"truth.noise.pos_m" = { dist = "log-uniform", low = 0.001, high = 0.1 }
"controller.r_diag[2]" = { dist = "choice", values = [1.0, 5.0] }
[[sweep.variants]]
name = "A"
[[sweep.variants]]
name = "B"
run = { controller = "lbsc" }
""")
    spec = sw.load_sweep(p)
    tasks = sw.tasks_of(spec)
    assert len(tasks) == 40 * 2 * 2
    assert [t.varied for t in tasks] == [t.varied for t in sw.tasks_of(sw.load_sweep(p))]
    by_draw: dict[int, list[sw.Task]] = {}
    for t in tasks:
        by_draw.setdefault(t.draw, []).append(t)
    for group in by_draw.values():  # one draw: the same values and noise seed for every base and variant
        assert all(t.varied == group[0].varied and t.seed == group[0].seed for t in group)
    tau0 = np.array(config.load(spec.bases[0].path).model.tau_s)
    taus = np.array([[t.varied[f"truth.tau_s[{i}]"] for i in range(4)] for t in tasks if t.variant == "A"])
    ratio = taus / tau0
    assert ratio.min() >= 0.6
    assert ratio.max() <= 1.4
    assert np.std(ratio[:, 0] - ratio[:, 1]) > 0.05  # the axes are drawn independently
    noise = np.array([t.varied["truth.noise.pos_m"] for t in tasks])
    assert noise.min() >= 0.001
    assert noise.max() <= 0.1
    assert {t.varied["controller.r_diag[2]"] for t in tasks} == {0, 1}
    t = next(t for t in tasks if t.varied["controller.r_diag[2]"] == 1)
    cfg = config.from_dict(t.data)
    assert cfg.controller.r_diag == (1.0, 1.0, 5.0, 1.0)  # only the indexed element changed
    assert cfg.truth.seed == t.seed


def test_toml_writer_round_trips() -> None:
    data: dict[str, Any] = {"obstacles": [{"center_m": [1.0, 2.0, 0.0], "shape": "cylinder"}],
                            "truth": {"gain_factor": 1.25, "gusts": [], "noise": {"pos_m": 1e-5}},
                            "scenario": {"name": "a \"b\" ψ", "runs": [{"label": "x", "horizon": 3}]},
                            "sim": {"pilot_mode_events": [[1.0, "POSCTL"]], "start_on_ground": False}}
    assert tomllib.loads(sw.toml_text(data, "# header")) == data


def test_failing_draws_are_reported_with_reproduction_configs(tmp_path: Path) -> None:
    """The gap: LBSC (no avoidance) enters the posts' safety region, NMPC with the penalty does not; a
    variant with an out-of-range key is reported per row with the config's message; the written
    draw configs reproduce the rows through `mavguide scenario`'s loop."""
    p = _write(tmp_path, """
[sweep]
base = "gap"
draws = 1
seed = 11
duration_s = 25.0
[sweep.random]
"truth.gain_factor" = { dist = "uniform", low = 1.2, high = 1.4 }
""" + NMPC_LBSC_VARIANTS + """[[sweep.variants]]
name = "broken"
set = { "controller.alpha1" = -1.0 }
""")
    spec = sw.load_sweep(p)
    assert any("broken" in w and "controller.alpha1" in w for w in spec.warnings)
    out = tmp_path / "out"
    summary, interrupted = sw.sweep(spec, out, sw.InlineExecutor(), plots=False)
    assert not interrupted
    rows = {r["variant"]: r for r in sw.read_rows(out)}
    assert rows["NMPC"]["success"] is True
    assert rows["NMPC"]["min_obstacle_clearance_m"] > 0.0
    lbsc = rows["LBSC"]
    assert lbsc["success"] is False
    assert lbsc["collision"] is True
    assert "collision" in lbsc["reason"]
    assert rows["broken"]["status"] == "config_error"
    assert "controller.alpha1" in rows["broken"]["reason"]
    assert "out of range" in rows["broken"]["reason"]
    agg = {a["variant"]: a for a in summary["aggregate"]}
    assert agg["LBSC"]["collision_rate"] == 1.0
    assert agg["NMPC"]["success_rate"] == 1.0
    assert agg["broken"]["error_rate"] == 1.0
    repro = out / "draws" / "gap-d0000--LBSC.toml"
    assert str(repro) in summary["reproduction_configs"]
    again = run_scenario(repro, tmp_path / "again", plots=False)["runs"][0]
    for k in ("rmse_pos_m", "min_obstacle_clearance_m", "final_pos_err_m", "u_total_variation", "steps"):
        assert again[k] == lbsc[k], k
    assert again["entered_safety_region"] is True
    assert (out / "rows.parquet").exists()
    import pyarrow.parquet as pq

    assert pq.read_table(out / "rows.parquet").num_rows == 3
    assert "| LBSC | 1 |" in (out / "aggregate.md").read_text()


def test_tune_picks_the_best_feasible_trial_and_writes_a_loadable_config(tmp_path: Path) -> None:
    p = _write(tmp_path, """
[sweep]
base = "circle"
draws = 2
seed = 1
duration_s = 3.0
[sweep.random]
"truth.gain_factor" = { dist = "uniform", low = 0.8, high = 1.2 }
[[sweep.variants]]
name = "NMPC"
[tune]
trials = 4
max_u_total_variation_p95 = 1e6
[tune.params]
"controller.alpha1" = { low = 0.1, high = 2.0, log = true }
""")
    spec = sw.load_sweep(p)
    ts = tu.load_tune(spec)
    res = tu.tune(spec, ts, tmp_path / "t", sw.InlineExecutor(), seed=0, log=lambda *_: None)
    with (tmp_path / "t" / "trials.csv").open() as fh:
        trials = list(csv.DictReader(fh))
    assert len(trials) == 4
    best = min(float(t["objective"]) for t in trials if t["feasible"] == "True")
    assert res["best"]["objective"] == pytest.approx(best)
    cfg = config.load(tmp_path / "t" / "best-circle.toml")
    assert cfg.controller.alpha1 == pytest.approx(res["best"]["controller.alpha1"])
    assert 0.1 <= cfg.controller.alpha1 <= 2.0
    rows = [json.loads(x) for x in (tmp_path / "t" / "rows.jsonl").read_text().splitlines()]
    assert sorted({r["trial"] for r in rows}) == [0, 1, 2, 3]
    assert all(math.isfinite(r["rmse_pos_m"]) for r in rows)


_CIRCLE = ('{{ path = "circle", center_m = [-0.707107, 0.707107, 1.5], radius_m = [1.0, 1.0], '
           'phase_rad = -0.785398, speed = {}, duration_s = 1.5, origin = "absolute" }}')
GRID_TUNE = """
[sweep]
name = "g"
base = "b.toml"
draws = 1
seed = 3
[sweep.set]
"truth.gain_factor" = 1.3
"truth.initial_state" = [0.0, 0.0, 1.5, 0.785398, 0.0, 0.0, 0.0, 0.0]
"sim" = { uplink_delay_s = 0.0, downlink_delay_s = 0.0 }
[sweep.grid]
"reference" = [
  {c02},
  {c05},
]
"truth.noise" = [{ pos_m = 0.005, vel_m_s = 0.01 }, { pos_m = 0.01, vel_m_s = 0.02 }]
[[sweep.variants]]
name = "NMPC"
[[sweep.variants]]
name = "LBSC"
run = { controller = "lbsc" }
[[sweep.variants]]
name = "paper"
set = { "compensation.filter" = false, "compensation.predict" = false }
[tune]
metric = "grid"
trials = 1
[tune.params]
"controller.r_rate_diag[0]" = { low = 10.0, high = 1000.0, log = true }
""".replace("{c02}", _CIRCLE.format(0.2)).replace("{c05}", _CIRCLE.format(0.5))


def test_tune_on_the_grid_flies_the_tuning_cells_and_reports_the_hold_out_apart(tmp_path: Path) -> None:
    """metric = "grid": the reference rows once (LBSC on every cell, paper on the clean ones), each
    trial the tuned variant on the tuning cells only, the objective the failing cells plus m/(1+m)
    of the judged table, the hold-out cells flown once with the best values and reported apart."""
    _write(tmp_path, '[reference]\norigin = "absolute"\n', "b.toml")
    spec = sw.load_sweep(_write(tmp_path, GRID_TUNE))
    ts = tu.load_tune(spec)
    res = tu.tune(spec, ts, tmp_path / "t", sw.InlineExecutor(), seed=0, log=lambda *_: None)
    # 4 cells: speed 0.2 m/s (tuning) and the middle speed 0.5 m/s (hold-out); clean = 0.5 cm, 0 ms
    ref = [json.loads(x) for x in (tmp_path / "t" / "reference-rows.jsonl").read_text().splitlines()]
    assert sorted((r["variant"], r["grid"]) for r in ref) == [
        ("LBSC", 0), ("LBSC", 1), ("LBSC", 2), ("LBSC", 3), ("paper", 0), ("paper", 2)]
    rows = [json.loads(x) for x in (tmp_path / "t" / "rows.jsonl").read_text().splitlines()]
    assert sorted((r["trial"], r["grid"]) for r in rows) == [(0, 0), (0, 1)]
    assert {r["variant"] for r in rows} == {"NMPC"}
    hold = [json.loads(x) for x in (tmp_path / "t" / "holdout-rows.jsonl").read_text().splitlines()]
    assert sorted(r["grid"] for r in hold) == [2, 3]
    g = res["grid"]
    assert [c["cell"] for c in g["tune_cells"]] == [0, 1]
    assert [c["cell"] for c in g["holdout_cells"]] == [2, 3]
    assert g["holdout"][0].startswith("holdout: ")
    best = res["best"]
    assert best["objective"] == pytest.approx(tu.grid_objective(g["tune_cells"]))
    assert int(best["objective"]) == 2 - best["grid_cells_ok"]
    # the same reference rows read back from a grid run (--reference-rows): every one must be there
    grid = tu._Grid(spec, ts)
    grid.use_reference_rows([*ref, *rows])
    assert sorted((r["variant"], r["grid"]) for r in grid.reference_rows) == sorted(
        (r["variant"], r["grid"]) for r in ref)
    with pytest.raises(MavguideError, match="lacks 1 of the reference runs"):
        tu.tune(spec, ts, tmp_path / "t3", sw.InlineExecutor(), trials=1, log=lambda *_: None,
                reference_rows=ref[:-1])


def test_grid_objective_counts_failing_cells_first() -> None:
    ok = {"ok": True, "rmse_vs_allowed": 0.9, "tv_vs_allowed": 0.5}
    bad = {"ok": False, "rmse_vs_allowed": 1.2, "tv_vs_allowed": 0.8}
    assert tu.grid_objective([ok, ok]) == pytest.approx(0.9 / 1.9)
    assert tu.grid_objective([ok, bad]) == pytest.approx(1 + 1.05 / 2.05)
    assert tu.grid_objective([ok, {**ok, "tv_vs_allowed": math.nan}]) == math.inf
    assert tu.grid_objective([]) == math.inf


def test_grid_tuning_keys_leave_the_reference_alone(tmp_path: Path) -> None:
    _write(tmp_path, '[reference]\norigin = "absolute"\n', "b.toml")
    text = GRID_TUNE.replace('"controller.r_rate_diag[0]"', '"compensation.process_sigma[0]"')
    with pytest.raises(ConfigError, match=r"tune\.params\.compensation\.process_sigma\[0\].*controller"):
        tu.load_tune(sw.load_sweep(_write(tmp_path, text)))
    text = GRID_TUNE.replace('name = "paper"', 'name = "paper2"')
    with pytest.raises(ConfigError, match=r"tune\.paper.*'paper'"):
        tu.load_tune(sw.load_sweep(_write(tmp_path, text)))


def test_bad_tune_table(tmp_path: Path) -> None:
    p = _write(tmp_path, HEAD + '[tune]\nmetric = "speed"\n[tune.params]\n'
               '"controller.alpha1" = { low = 1, high = 2 }\n')
    with pytest.raises(ConfigError, match=r"tune\.metric.*'rmse_pos_m'"):
        tu.load_tune(sw.load_sweep(p))
    p = _write(tmp_path, HEAD + '[tune]\n[tune.params]\n"controller.alpha1" = { low = 0.5, high = 200 }\n')
    with pytest.raises(ConfigError, match=r"controller\.alpha1.*out of range"):
        tu.load_tune(sw.load_sweep(p))


def test_worker_cache_keeps_the_most_recently_used_guidance_laws() -> None:
    c = se._LruCache()
    for i in range(se.CACHE_SIZE):
        c[i] = i
    assert c.get(0) == 0  # 0 is now the most recent
    c["new"] = 1
    assert 0 in c
    assert 1 not in c  # the least recently used went
    assert len(c) == se.CACHE_SIZE


def test_parquet_columns_get_one_type(tmp_path: Path) -> None:
    """A grid of 3 and 7.5 (ints and floats) or a column of numbers and strings still writes Parquet."""
    import pyarrow as pa

    rows = [{"g": 3, "s": "a", "m": None}, {"g": 7.5, "s": 2, "m": 1.0}]
    t = pa.Table.from_pylist(sr._typed_columns(rows, ["g", "s", "m"]))
    assert t.column("g").to_pylist() == [3.0, 7.5]
    assert t.column("s").to_pylist() == ["a", "2"]
    assert t.column("m").to_pylist() == [None, 1.0]


def test_fewer_draws_are_a_prefix_of_more() -> None:
    """--draws N: draw i is the same draw whatever the count (seeded with (seed, i))."""
    path = sw.find_sweep("section5")
    few, many = sw.tasks_of(sw.load_sweep(path, draws=2)), sw.tasks_of(sw.load_sweep(path, draws=3))
    assert len(few) == 2 * 4 * 2
    assert len(many) == 3 * 4 * 2
    assert [(t.case, t.variant, t.varied, t.seed) for t in few] == [
        (t.case, t.variant, t.varied, t.seed) for t in many if t.draw < 2]


def test_tune_bases_must_be_sweep_bases(tmp_path: Path) -> None:
    p = _write(tmp_path, HEAD + '[tune]\nbases = ["gap"]\n[tune.params]\n'
               '"controller.alpha1" = { low = 1, high = 2 }\n')
    with pytest.raises(ConfigError, match=r"tune\.bases.*'circle'"):
        tu.load_tune(sw.load_sweep(p))
    assert tu.load_tune(sw.load_sweep(sw.find_sweep("section5"))).bases == ("circle", "sinusoid-wind")
    assert tu.load_tune(sw.load_sweep(sw.find_sweep("grid"))).metric == "grid"  # the shipped grid's [tune]


def test_a_resumed_sweep_may_grow_its_draws_but_not_change_its_file(tmp_path: Path) -> None:
    p = _write(tmp_path, HEAD + '[sweep.random]\n'
               '"truth.gain_factor" = { dist = "uniform", low = 0.8, high = 1.2 }\n')
    out = tmp_path / "out"
    sw.sweep(sw.load_sweep(p), out, sw.InlineExecutor(), plots=False)
    first = sw.read_rows(out)
    assert len(first) == 2
    summary, _ = sw.sweep(sw.load_sweep(p, draws=3), out, sw.InlineExecutor(), resume=True, plots=False)
    rows = sw.read_rows(out)
    assert len(rows) == 3  # only draw 2 ran
    assert rows[:2] == first
    assert summary["runs"] == 3
    p.write_text(p.read_text().replace("high = 1.2", "high = 1.3"))
    with pytest.raises(MavguideError, match="another sweep"):
        sw.sweep(sw.load_sweep(p, draws=3), out, sw.InlineExecutor(), resume=True, plots=False)
    with pytest.raises(MavguideError, match="--resume"):
        sw.sweep(sw.load_sweep(p), out, sw.InlineExecutor(), plots=False)


def test_progress_line_rate_and_eta_on_a_virtual_clock() -> None:
    import io

    now = [0.0]
    stream = io.StringIO()
    prog = se.Progress(10, 2, stream=stream, clock=lambda: now[0])
    now[0] = 4.0
    prog.update(2)  # 2 runs in 4 s: 0.5 runs/s, 6 left: 12 s
    line = prog.line()
    assert "4/10" in line
    assert "0.50 runs/s" in line
    assert "ETA 0m12s" in line
    assert "4/10" in stream.getvalue()  # not a terminal: one line per 10 %

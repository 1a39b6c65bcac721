"""``[sweep.obstacles]`` (obstacles drawn beside the reference), ``[sweep.set]``, ``sweep.converged_m``
and in-process runs over the simulated [sim] link: validation, reproducibility, a tiny
sweep whose drawn draw replays through ``mavguide scenario``'s loop."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from mavguide import config
from mavguide.app import sweep as sw
from mavguide.config import ConfigError
from mavguide.control.reference import build_reference
from mavguide_sim.scenarios import run_config, run_scenario, summarize

LINE = '{ path = "line", start_m = [0.0, 0.0, 1.5], direction = [1.0, 0.0, 0.0], speed = 0.25 }'
CIRCLE = '{ path = "circle", center_m = [0.0, 0.0, 1.5], radius_m = [0.6, 0.6], speed = 0.5 }'
# a 12 s line with room on both sides
HEAD = f"""
[sweep]
base = "circle"
draws = 6
seed = 5
duration_s = 12.0
[sweep.set]
"reference" = {LINE}
"truth.initial_state" = [0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0]
[sweep.random]
"truth.gain_factor" = {{ dist = "uniform", low = 0.8, high = 1.2 }}
"""
OBST = """
[sweep.obstacles]
count = [1, 3]
side_m = [0.45, 0.8]
safe_radius_m = [0.2, 0.3]
along_s = [2.0, 8.0]
"""
VARIANTS = ('[[sweep.variants]]\nname = "NMPC"\n'
            '[[sweep.variants]]\nname = "LBSC"\nrun = { controller = "lbsc" }\n')


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(("table", "needles"), [
    ("colour = 1\n", ["sweep.obstacles.colour", "unknown key", "side_m"]),
    ('side_m = 0.5\n', ["sweep.obstacles.count", "required"]),
    ("count = [0, 30]\nside_m = 0.5\n", ["sweep.obstacles.count", "<= 20"]),
    ("count = [2, 1]\nside_m = 0.5\n", ["sweep.obstacles.count", "must be <= high"]),
    ("count = 1.5\nside_m = 0.5\n", ["sweep.obstacles.count", "an integer"]),
    ("count = 1\n", ["sweep.obstacles.side_m", "required"]),
    ("count = 1\nside_m = [0.3, 0.8]\nsafe_radius_m = 0.3\n",
     ["sweep.obstacles.side_m", "reach over the reference"]),
    ("count = 1\nside_m = 0.5\nsafe_radius_m = -0.1\n", ["sweep.obstacles.safe_radius_m", "> 0"]),
    ('count = 1\nside_m = 0.5\nshape = "cube"\n', ["sweep.obstacles.shape", "'sphere', 'cylinder'"]),
    ("count = 1\nside_m = 0.5\nmargin_m = -1\n", ["sweep.obstacles.margin_m", ">= 0"]),
    # checked on the draw's config: the run is 12 s long
    ("count = 1\nside_m = 0.5\nalong_s = [2.0, 15.0]\n", ["sweep.obstacles.along_s", "past the end", "12 s"]),
    # the config's own range check of the obstacle's keys
    ("count = [0, 1]\nside_m = 0.5\nsharpness = 50000.0\n", ["obstacles[0].sharpness", "<= 10000"]),
])
def test_bad_obstacle_tables_name_file_key_and_range(tmp_path: Path, table: str, needles: list[str]) -> None:
    p = _write(tmp_path, HEAD + "[sweep.obstacles]\n" + table)
    with pytest.raises(ConfigError) as ei:
        sw.load_sweep(p)
    msg = str(ei.value)
    assert str(p) in msg
    for n in needles:
        assert n in msg, msg


def test_a_key_both_set_and_varied_is_an_error(tmp_path: Path) -> None:
    p = _write(tmp_path, HEAD + '[sweep.grid]\n"truth.gain_factor" = [1.0]\n')
    with pytest.raises(ConfigError, match=r"also in sweep\.grid"):
        sw.load_sweep(p)
    p = _write(tmp_path, HEAD.replace("[sweep.set]\n", '[sweep.set]\n"truth.gain_factor" = 1.0\n'))
    with pytest.raises(ConfigError, match=r"sweep\.set\.truth\.gain_factor.*fix it or vary it"):
        sw.load_sweep(p)


def test_obstacles_are_drawn_beside_a_safe_reference_reproducibly(tmp_path: Path) -> None:
    """The same obstacles for every variant, the same for the same seed, a prefix with fewer draws;
    every other varied key keeps its values; the whole reference stays margin_m outside each r_s."""
    spec = sw.load_sweep(_write(tmp_path, HEAD + OBST + VARIANTS))
    tasks = sw.tasks_of(spec)
    plain = sw.tasks_of(sw.load_sweep(_write(tmp_path, HEAD + VARIANTS, "plain.toml")))
    again = sw.tasks_of(sw.load_sweep(_write(tmp_path, HEAD + OBST + VARIANTS, "again.toml"), draws=3))
    assert [t.data["obstacles"] for t in again] == [t.data["obstacles"] for t in tasks if t.draw < 3]
    assert [t.varied["truth.gain_factor"] for t in tasks] == [t.varied["truth.gain_factor"] for t in plain]
    assert [t.seed for t in tasks] == [t.seed for t in plain]
    counts = set()
    for nmpc, lbsc in zip(tasks[::2], tasks[1::2], strict=True):
        assert nmpc.data["obstacles"] == lbsc.data["obstacles"]
        cfg = config.from_dict(nmpc.data)
        assert len(cfg.obstacles) == nmpc.varied["obstacles.placed"] == nmpc.varied["obstacles.requested"]
        counts.add(len(cfg.obstacles))
        ts = np.linspace(0.0, 12.0, 241)
        path, _ = build_reference(cfg.reference).sample(ts)
        for ob in cfg.obstacles:
            assert 0.2 <= ob.safe_radius_m <= 0.3
            d = np.linalg.norm(path[:, 0:3] - np.asarray(ob.center_m), axis=1)
            assert d.min() >= ob.safe_radius_m + 0.1 - 1e-9  # the reference is safe
            assert 0.45 - 1e-9 <= d.min() <= 0.8 + 1e-9      # and the obstacle is beside it
            k = int(np.argmin(d))
            assert 2.0 - 0.1 <= ts[k] <= 8.0 + 0.1           # passed inside along_s
            assert abs(ob.center_m[2] - 1.5) < 1e-9          # at the path's height
    assert len(counts) > 1  # the count is drawn
    # a closed path that comes back over every obstacle's side: the whole path is checked; with the
    # final stretch to keep clear by more than the circle allows, no obstacle has room (fewer kept)
    ob3 = HEAD.replace(LINE, CIRCLE) + OBST.replace("count = [1, 3]", "count = 3")
    for text, name in ((ob3, "circle.toml"), (ob3 + "end_clear_s = 3.0\nend_clear_m = 2.5\n", "tight.toml")):
        for t in sw.tasks_of(sw.load_sweep(_write(tmp_path, text, name))):
            cfg = config.from_dict(t.data)
            assert t.varied["obstacles.requested"] == 3
            assert t.varied["obstacles.placed"] == len(cfg.obstacles) == (0 if name == "tight.toml" else 3)
            path, _ = build_reference(cfg.reference).sample(np.linspace(0.0, 12.0, 241))
            for ob in cfg.obstacles:
                d = np.linalg.norm(path[:, 0:3] - np.asarray(ob.center_m), axis=1)
                assert d.min() >= ob.safe_radius_m + 0.1 - 1e-9


def test_a_run_over_the_link_is_evaluates_fly_linked() -> None:
    """The [sim] link (40 ms each way, 50 Hz telemetry, 5 ms solves) makes run_config (scenarios,
    sweeps) fly what mavguide evaluate's fly_linked flies: the same numbers; and it is not a
    no-op (the default 2 ms link flies differently)."""
    from mavguide.app.evaluate import LinkSpec, fly_linked

    cfg = config.load(config.find_config("default"))
    data = {"reference": {"path": "line", "start_m": [0.0, 0.0, 1.5], "speed": 0.3, "duration_s": 3.0,
                          "origin": "absolute"},
            "truth": {"initial_state": [0.1, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0], "seed": 7,
                      "noise": {"pos_m": 0.01, "vel_m_s": 0.02}},
            "sim": {"seed": 7, "uplink_delay_s": 0.04, "downlink_delay_s": 0.04, "uplink_jitter_s": 0.0,
                    "downlink_jitter_s": 0.0, "local_position_rate_hz": 50.0},
            "model": {"gain": list(cfg.model.gain), "tau_s": list(cfg.model.tau_s)},
            "compensation": {"filter": True, "predict": True}}
    c = config.from_dict(data)
    ours = summarize(run_config(c, config.RunConfig(label="nmpc")))
    theirs = fly_linked(c, link=LinkSpec(rtt_s=0.08), seed=7)
    for k in ("rmse_pos_m", "final_pos_err_m", "u_total_variation", "max_abs_u", "steps"):
        assert ours[k] == theirs[k], k
    direct = summarize(run_config(config.from_dict({k: v for k, v in data.items() if k != "sim"}),
                                  config.RunConfig(label="nmpc")))
    assert direct["u_total_variation"] != ours["u_total_variation"]  # the link is not a no-op


def test_tiny_sweep_with_drawn_obstacles_replays_through_mavguide_scenario(tmp_path: Path) -> None:
    """Two draws over the link with obstacles beside the line: rows count the obstacles and judge
    convergence; the worst draw's draws/ID.toml holds its obstacles and replays to the same numbers."""
    text = (HEAD.replace("draws = 6", "draws = 2\nconverged_m = 0.3").replace("12.0", "8.0")
            .replace("[sweep.random]", '"sim.uplink_delay_s" = 0.03\n"sim.downlink_delay_s" = 0.03\n'
                     '[sweep.random]')
            + OBST.replace("[2.0, 8.0]", "[2.0, 5.0]") + '[[sweep.variants]]\nname = "NMPC"\n')
    spec = sw.load_sweep(_write(tmp_path, text))
    out = tmp_path / "out"
    summary, interrupted = sw.sweep(spec, out, sw.InlineExecutor(), plots=False)
    assert not interrupted
    rows = sw.read_rows(out)
    assert len(rows) == 2
    for r in rows:
        assert r["status"] == "ok"
        assert r["obstacles.placed"] >= 1
        assert r["min_obstacle_clearance_m"] is not None  # the flown config had the obstacles
        assert r["converged"] == (r["final_pos_err_m"] < 0.3)
        assert r["success"] == (r["converged"] and not r["collision"] and not r["diverged"])
    agg = summary["aggregate"][0]
    assert agg["converged_rate"] == sum(r["converged"] for r in rows) / 2
    assert "per number of obstacles drawn" in (out / "aggregate.md").read_text()
    assert (out / "aggregate_by_obstacles.csv").exists()
    worst = max(rows, key=lambda r: r["rmse_pos_m"])
    repro = out / "draws" / f"{worst['case']}--NMPC.toml"
    assert str(repro) in summary["reproduction_configs"]
    data = tomllib.loads(repro.read_text())
    assert len(data["obstacles"]) == worst["obstacles.placed"]
    assert data["sim"]["uplink_delay_s"] == 0.03
    again = run_scenario(repro, tmp_path / "again", plots=False)["runs"][0]
    for k in ("rmse_pos_m", "min_obstacle_clearance_m", "final_pos_err_m", "u_total_variation", "steps"):
        assert again[k] == worst[k], k


def test_the_shipped_randomised_evaluation() -> None:
    """configs/sweeps/random.toml: ≥ 200 draws, K and τ ±40 % per axis, noise, a drawn gust, the
    60 ms link, 0–3 obstacles beside the reference, NMPC (the daemon default) and LBSC."""
    spec = sw.load_sweep(sw.find_sweep("random"))
    assert spec.warnings == ()  # modelled solve times: reproducible
    assert spec.draws >= 200
    assert [v.name for v in spec.variants] == ["NMPC", "LBSC"]
    assert spec.obstacles is not None
    assert spec.obstacles.count == (0, 3)
    tasks = sw.tasks_of(sw.load_sweep(sw.find_sweep("random"), draws=4))
    for t in tasks:
        cfg = config.from_dict(t.data)
        assert (cfg.sim.uplink_delay_s, cfg.sim.downlink_delay_s) == (0.03, 0.03)
        assert (cfg.truth.noise.pos_m, cfg.truth.noise.vel_m_s) == (0.01, 0.02)
        assert len(cfg.truth.gusts) == 1
        assert cfg.truth.gain is not None
        assert cfg.truth.tau_s is not None
        for true, model in ((cfg.truth.gain, cfg.model.gain), (cfg.truth.tau_s, cfg.model.tau_s)):
            ratio = np.asarray(true) / np.asarray(model)
            assert np.all((ratio >= 0.6) & (ratio <= 1.4))
        assert cfg.reference.origin == "absolute"
        assert cfg.controller.r_rate_diag == config.load(config.find_config("default")).controller.r_rate_diag


def test_evaluate_random_is_a_front_over_the_sweep(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """`mavguide evaluate random` runs configs/sweeps/random.toml (no second randomised loop)."""
    import json

    from mavguide.app import evaluate

    out = tmp_path / "out"
    assert evaluate.main(["random", "--out", str(out), "--draws", "1", "--workers", "0", "--no-plots"]) == 0
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["name"] == "random"
    assert meta["fingerprint"] == sw.load_sweep(sw.find_sweep("random")).fingerprint
    rows = sw.read_rows(out)
    assert sorted(r["variant"] for r in rows) == ["LBSC", "NMPC"]
    assert all(r["status"] == "ok" and "converged" in r for r in rows)
    assert "| NMPC | 1 |" in capsys.readouterr().out

"""PNG figures of closed-loop runs, in the spirit of the paper's Figures 2–8 (matplotlib, Agg).

- ``trajectory.png``: the path (3-D when the reference climbs, else the xoy plane) with the
  reference dashed and each obstacle's safety region r_s;
- ``states.png``: the eight states against their references (Fig. 3);
- ``inputs.png``: the four commands with the ±u_max box (Figs. 4, 6, 8);
- ``errors.png``: position error, V (14), obstacle clearance and wind over time.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mavguide.config import Config

if TYPE_CHECKING:
    from mavguide_sim.scenarios import RunTrace

STATE_NAMES = ["x [m]", "y [m]", "z [m]", "ψ [rad]", "u [m/s]", "v [m/s]", "w [m/s]", "r [rad/s]"]
INPUT_NAMES = ["u_x [m/s]", "u_y [m/s]", "u_z [m/s]", "u_ψ [rad/s]"]


def _obstacle_circles(ax: plt.Axes, cfg: Config) -> None:
    for ob in cfg.obstacles:
        th = np.linspace(0, 2 * np.pi, 100)
        cx, cy, _ = ob.center_m
        ax.plot(cx + ob.safe_radius_m * np.cos(th), cy + ob.safe_radius_m * np.sin(th), "k--", lw=1)
        ax.plot([cx], [cy], "kx")


def _save(fig: plt.Figure, path: Path, dpi: int) -> Path:
    """Lay out, write and close a figure; returns its path."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_scenario(cfg: Config, traces: Sequence[RunTrace], out: Path) -> list[Path]:
    """Write the four figures for ``traces`` into ``out``; returns their paths."""
    paths = []
    name = cfg.scenario.name
    ref = traces[0].ref
    climbs = float(np.ptp(ref[:, 2])) > 0.1
    fig = plt.figure(figsize=(7, 6))
    if climbs:
        ax3 = fig.add_subplot(projection="3d")
        ax3.plot(ref[:, 0], ref[:, 1], ref[:, 2], "g--", label="reference")
        for tr in traces:
            ax3.plot(tr.state[:, 0], tr.state[:, 1], tr.state[:, 2], label=tr.label)
        ax3.set_xlabel("x (east) [m]")
        ax3.set_ylabel("y (north) [m]")
        ax3.set_zlabel("z (up) [m]")
        ax3.legend()
    else:
        ax = fig.add_subplot()
        for tr in traces:
            ax.plot(tr.ref[:, 0], tr.ref[:, 1], "--", lw=0.8, color="0.5")
        ax.plot([], [], "--", color="0.5", label="reference")
        for tr in traces:
            ax.plot(tr.state[:, 0], tr.state[:, 1], label=tr.label)
        _obstacle_circles(ax, cfg)
        ax.set_xlabel("x (east) [m]")
        ax.set_ylabel("y (north) [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{name}: trajectories")
    paths.append(_save(fig, out / "trajectory.png", dpi=110))

    fig, axs = plt.subplots(4, 2, figsize=(11, 9), sharex=True)
    for i, ax in enumerate(axs.T.ravel()):
        ax.plot(traces[0].t_s, traces[0].ref[:, i], "g--", label="reference")
        for tr in traces:
            ax.plot(tr.t_s, tr.state[:, i], label=tr.label, lw=1)
        ax.set_ylabel(STATE_NAMES[i])
        ax.grid(True, alpha=0.3)
    axs[0, 0].legend(fontsize=7)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"{name}: states (ENU/FLU)")
    paths.append(_save(fig, out / "states.png", dpi=100))

    fig, axs = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    um = cfg.controller.u_max
    for i, ax in enumerate(axs):
        for tr in traces:
            ax.step(tr.t_s, tr.command[:, i], where="post", label=tr.label, lw=1)
        ax.axhline(um, color="k", ls=":", lw=0.8)
        ax.axhline(-um, color="k", ls=":", lw=0.8)
        ax.set_ylabel(INPUT_NAMES[i])
        ax.grid(True, alpha=0.3)
    axs[0].legend(fontsize=7)
    axs[-1].set_xlabel("t [s]")
    fig.suptitle(f"{name}: commands (box ±u_max dotted)")
    paths.append(_save(fig, out / "inputs.png", dpi=100))

    has_obs = bool(cfg.obstacles)
    has_wind = any(float(np.max(np.abs(tr.wind))) > 0 for tr in traces)
    rows = 2 + int(has_obs) + int(has_wind)
    fig, axs = plt.subplots(rows, 1, figsize=(9, 2.2 * rows + 1), sharex=True)
    for tr in traces:
        err = np.linalg.norm(tr.state[:, 0:3] - tr.ref[:, 0:3], axis=1)
        axs[0].semilogy(tr.t_s, np.maximum(err, 1e-6), label=tr.label, lw=1)
        axs[1].semilogy(tr.t_s, np.maximum(tr.lyapunov, 1e-9), label=tr.label, lw=1)
    axs[0].set_ylabel("‖p − p_r‖ [m]")
    axs[1].set_ylabel("V (14)")
    k = 2
    if has_obs:
        for tr in traces:
            axs[k].plot(tr.t_s, tr.clearance_m, label=tr.label, lw=1)
        axs[k].axhline(0.0, color="k", ls="--", lw=0.8)
        axs[k].set_ylabel("clearance − r_s [m]")
        k += 1
    if has_wind:
        axs[k].plot(traces[0].t_s, traces[0].wind, lw=1)
        axs[k].set_ylabel("wind [m/s]")
    for ax in axs:
        ax.grid(True, alpha=0.3)
    axs[0].legend(fontsize=7)
    axs[-1].set_xlabel("t [s]")
    fig.suptitle(f"{name}: errors")
    paths.append(_save(fig, out / "errors.png", dpi=100))
    return paths

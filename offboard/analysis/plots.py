"""Figures in the paper's layout (Figs. 6, 7, 9, 10). Files only at the edge: each function writes a PNG."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from offboard.core.region import RegionGrid


def trajectory_figure(columns: dict[str, np.ndarray], title: str, path: Path, setpoint: dict | None = None) -> None:
    """Fig. 7 (ideal) layout: position, attitude, velocity and image errors against time.

    With ``setpoint`` (the perturbed case) a third row adds the close-up of Fig. 10: pitch and v_x in
    the last third of the run, with the desired values.
    """
    t = columns["t"]
    rows = 3 if setpoint else 2
    fig, ax = plt.subplots(rows, 2, figsize=(11, 3.2 * rows), sharex=False)
    ax = np.atleast_2d(ax)
    for name in ("x", "y", "z"):
        ax[0, 0].plot(t, columns[name], label=name)
    ax[0, 0].set_title("position (NED) [m]")
    for name in ("roll", "pitch", "yaw"):
        ax[0, 1].plot(t, np.degrees(columns[name]), label=name)
    ax[0, 1].set_title("attitude [deg]")
    for name in ("vx", "vy", "vz"):
        ax[1, 0].plot(t, columns[name], label=name)
    ax[1, 0].set_title("velocity (NED) [m/s]")
    ax[1, 1].semilogy(t, np.maximum(columns["delta1_norm"], 1e-12), label="|delta1|")
    ax[1, 1].semilogy(t, np.maximum(columns["lyapunov"], 1e-16), label="Lyapunov L")
    ax[1, 1].set_title("image error and Lyapunov function")
    if setpoint:
        tail = t >= t[-1] * 2.0 / 3.0
        ax[2, 0].plot(t[tail], np.degrees(columns["pitch"][tail]), label="pitch")
        ax[2, 0].axhline(0.0, color="k", lw=0.8, ls="--", label="ideal set point")
        ax[2, 0].set_title("steady state: pitch [deg] (Fig. 10)")
        ax[2, 1].plot(t[tail], columns["v_forward"][tail], label="v_x")
        ax[2, 1].axhline(setpoint["speed"], color="k", lw=0.8, ls="--", label="v_d")
        if "predicted_speed" in setpoint:
            ax[2, 1].axhline(setpoint["predicted_speed"], color="r", lw=0.8, ls=":", label="steady-state analysis")
        ax[2, 1].set_title("steady state: forward speed [m/s] (Fig. 10)")
    for a in ax.flat:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
        a.set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def region_figure(
    grid: RegionGrid,
    line_points: np.ndarray,
    lambda_min: float,
    lambda_max: float,
    path: Path,
    trajectory: np.ndarray | None = None,
) -> None:
    """Fig. 6: lambda_min(Q) and lambda_max(Q) over the (y, z) cross-section, Upsilon shaded."""
    fig, ax = plt.subplots(1, 2, figsize=(12, 5), sharey=True)
    extent = [grid.y[0], grid.y[-1], grid.z[-1], grid.z[0]]
    for a, data, name, bound in (
        (ax[0], grid.lam_min, "lambda_min(Q)", lambda_min),
        (ax[1], grid.lam_max, "lambda_max(Q)", lambda_max),
    ):
        im = a.imshow(np.log10(np.maximum(data, 1e-6)), extent=extent, aspect="equal", cmap="viridis")
        fig.colorbar(im, ax=a, label=f"log10 {name} [1/m]")
        a.contour(grid.y, grid.z, data, levels=[bound], colors="w", linewidths=1.0)
        a.contourf(grid.y, grid.z, grid.inside.astype(float), levels=[0.5, 1.5], colors="none", hatches=["//"])
        a.plot(line_points[:, 0], line_points[:, 1], "ro", mfc="none", ms=8, label="target lines")
        if trajectory is not None:
            a.plot(trajectory[:, 0], trajectory[:, 1], "w-", lw=1.2, label="ideal closed loop")
        a.set_xlabel("y [m]")
        a.set_title(f"{name} (hatched: Upsilon, {lambda_min} < lambda(Q) < {lambda_max})", fontsize=9)
        a.legend(fontsize=8, loc="lower right")
    ax[0].set_ylabel("z (NED, up is negative) [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

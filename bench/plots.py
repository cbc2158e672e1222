"""Plots of a run (PNG)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from bench.metrics import BAND_DEG


def plot_run(
    path: Path,
    time_s: np.ndarray,
    arm_deg: np.ndarray,
    ref_deg: np.ndarray,
    torque_cmd_nm: np.ndarray,
    torque_applied_nm: np.ndarray | None,
    title: str,
    arm_label: str = "arm position θa (arm encoder)",
) -> None:
    """Arm position against time with the +-0.02 deg band, and the torque below."""
    fig, (ax_pos, ax_zoom, ax_tau) = plt.subplots(
        3, 1, figsize=(9, 9), sharex=True, gridspec_kw={"height_ratios": [2, 2, 1.4]}
    )
    target = float(ref_deg[-1])
    for ax in (ax_pos, ax_zoom):
        ax.plot(time_s, ref_deg, "k--", lw=1, label="reference r")
        ax.plot(time_s, arm_deg, "C0", lw=1.4, label=arm_label)
        ax.axhline(target + BAND_DEG, color="C3", ls=":", lw=1)
        ax.axhline(target - BAND_DEG, color="C3", ls=":", lw=1, label=f"±{BAND_DEG} deg band")
        ax.set_ylabel("deg")
        ax.grid(alpha=0.3)
    ax_pos.set_title(title)
    ax_pos.legend(loc="lower right", fontsize=8)
    span = max(abs(target) * 0.1, 10 * BAND_DEG)
    ax_zoom.set_ylim(target - span, target + span)
    ax_zoom.set_title("zoom on the target", fontsize=9)
    ax_tau.plot(time_s, torque_cmd_nm, "C1", lw=1, label="torque command")
    if torque_applied_nm is not None:
        ax_tau.plot(time_s, torque_applied_nm, "C2", lw=0.8, alpha=0.8, label="torque applied")
    ax_tau.set_ylabel("Nm")
    ax_tau.set_xlabel("time since enable (s)")
    ax_tau.grid(alpha=0.3)
    ax_tau.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)

"""Outputs of the replays: JSON summaries and overlay plots, each written whole or not at all."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.replay.compare import SignalStats
from protocols.errors import ConfigError


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def check_writable(*paths: Path | None) -> None:
    """Refuse outputs whose directory does not exist, before any work is done."""
    for p in paths:
        if p is not None and not p.parent.resolve().is_dir():
            raise ConfigError(f"cannot write {p}: no directory {p.parent}")


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """``data`` as JSON, atomically (a reader never sees half a file)."""
    tmp = _tmp(path)
    try:
        tmp.write_text(json.dumps(data, indent=1) + "\n")
        tmp.replace(path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"cannot write {path}: {err}") from err


def plot_signals(path: Path, signals: Mapping[str, SignalStats], title: str,
                 labels: tuple[str, str] = ("recorded", "replayed")) -> None:
    """One panel per mapped object: expected and got against time, and their difference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [s for s in signals.values() if s.count]
    fig, axes = plt.subplots(max(1, len(shown)), 2, figsize=(11, 2.4 * max(1, len(shown))),
                             squeeze=False)
    for row, s in zip(axes, shown, strict=False):
        t = np.asarray(s.t_s)
        exp, got = np.asarray(s.expected, float), np.asarray(s.got, float)
        row[0].plot(t, exp, lw=1.2, label=labels[0])
        row[0].plot(t, got, lw=0.8, ls="--", label=labels[1])
        row[0].set_ylabel(s.key.key, fontsize=8)
        row[0].set_title(s.key.name, fontsize=8)
        row[0].legend(fontsize=7)
        row[1].plot(t, got - exp, lw=0.8, color="C3")
        row[1].set_title(f"{labels[1]} - {labels[0]}: max {s.max_abs:g}, rms {s.rms:.3g}",
                         fontsize=8)
        for ax in row:
            ax.grid(alpha=0.3)
    axes[-1][0].set_xlabel("trace time (s)")
    axes[-1][1].set_xlabel("trace time (s)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_overlay(path: Path, series: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray,
                                                    np.ndarray]],
                 title: str, labels: tuple[str, str]) -> None:
    """Panels of (name, t_base, base, t_new, new)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(max(1, len(series)), 1, figsize=(10, 2.4 * max(1, len(series))),
                             squeeze=False, sharex=True)
    for ax, (name, tb, b, tn, n) in zip(axes[:, 0], series, strict=False):
        ax.plot(tb, b, lw=1.2, label=labels[0])
        ax.plot(tn, n, lw=0.8, ls="--", label=labels[1])
        ax.set_ylabel(name, fontsize=8)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    axes[-1][0].set_xlabel("simulated time (s)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _save(fig: Any, path: Path) -> None:
    tmp = _tmp(path).with_suffix(path.suffix or ".png")
    try:
        fig.savefig(tmp, dpi=90)
        tmp.replace(path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"cannot write {path}: {err}") from err

"""The run's picture: ``summary.png`` (position, errors, command, velocity, loop timing)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["plot_run"]


def plot_run(run_dir: str | Path, title: str = "") -> Path:
    """``summary.png``: position and reference, errors, command, velocity, wake latency."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.node.control_node import CONTROL_RECORD
    from hil.rt import jitter
    from hil.rt.mapped import load_records

    run_dir = Path(run_dir)
    c = load_records(run_dir / "control.npy", CONTROL_RECORD, "controller signal log")
    j = jitter.load(run_dir / "jitter.npy")
    # fixed margins: the constrained layout engine took a second of the run's end
    fig, ax = plt.subplots(5, 1, figsize=(9, 12))
    fig.subplots_adjust(left=0.09, right=0.97, top=0.95, bottom=0.04, hspace=0.45)
    t = c["t"]
    ax[0].plot(t, c["y_ref"] * 1e3, label="reference")
    ax[0].plot(t, c["y_meas"] * 1e3, "--", label="measured")
    ax[0].set_ylabel("position [mm]")
    ax[0].legend(loc="upper right")
    run = c["state"] == 1
    err = np.where(run, (c["y_meas"] - c["y_ref"]) * 1e3, np.nan)
    ax[1].plot(t, err)
    ax[1].set_ylabel("tracking error [mm]")
    fault = c["state"] == 2
    if fault.any():  # shade FAULT intervals (0 V sent) on the error and command panels
        edges = np.flatnonzero(np.diff(np.r_[0, fault.astype(np.int8), 0]))
        for k, (a, b) in enumerate(zip(edges[::2], edges[1::2])):
            for axis in (ax[1], ax[2]):
                axis.axvspan(t[a], t[min(b, len(t) - 1)], color="red", alpha=0.15,
                             label="FAULT (0 V)" if k == 0 and axis is ax[1] else None)
        ax[1].legend(loc="upper right")
    ax[2].plot(t, c["u"])
    ax[2].set_ylabel("valve command [V]")
    ax[3].plot(t, c["v_ref"], label="v reference")
    ax[3].plot(t, c["v_est"], label="v estimated", alpha=0.8)
    ax[3].set_ylabel("velocity [m/s]")
    ax[3].legend(loc="upper right")
    for a in ax[:4]:
        a.set_xlabel("time [s]")
        a.grid(True, alpha=0.3)
    lat = (j["wake_ns"] - j["planned_ns"]) * 1e-3
    comp = j["compute_ns"] * 1e-3
    if len(comp):
        top = max(lat.max() if len(lat) else 0.0, comp.max())
        bins = np.logspace(-1, max(1.0, math.log10(top + 1)), 60)
        if lat.max() > 0:
            ax[4].hist(np.clip(lat, 0.1, None), bins=bins, alpha=0.6, label="wake latency")
        else:
            ax[4].set_title("lockstep clock: no wake latency (simulated time)", fontsize=9)
        ax[4].hist(np.clip(comp, 0.1, None), bins=bins, alpha=0.6, label="compute time")
        ax[4].set_xscale("log")
        ax[4].set_yscale("log")
        ax[4].legend()
    ax[4].set_xlabel("[us]")
    ax[4].set_ylabel("cycles")
    fig.suptitle(title or run_dir.name)
    out = run_dir / "summary.png"
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out

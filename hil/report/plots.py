"""PNG plots of a report: period histograms, period against time, latency histogram, bus load."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from hil.report.report import FileReport

__all__ = ["write_plots"]

_MAX_POINTS = 200_000  # per series in a time plot; beyond that, keep the extremes of each bucket


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "log"


def _decimate(t: np.ndarray, y: np.ndarray, limit: int = _MAX_POINTS):
    """At most ``limit`` points, keeping each bucket's min and max (spikes stay visible)."""
    if len(t) <= limit:
        return t, y
    buckets = limit // 2
    edges = np.linspace(0, len(t), buckets + 1).astype(np.int64)
    lo = np.minimum.reduceat(y, edges[:-1])
    hi = np.maximum.reduceat(y, edges[:-1])
    tt = t[edges[:-1]]
    return np.repeat(tt, 2), np.column_stack((lo, hi)).ravel()


def write_plots(report: FileReport, folder: str | Path) -> list[Path]:
    """Write the PNGs of one log's report into ``folder`` (created); returns their paths.

    Files, per channel: ``<log>_<channel>_period_hist_<ID>.png`` (one per ID, log-scale counts),
    ``<log>_<channel>_period_vs_time.png``, ``<log>_<channel>_latency_hist.png`` (if there is a
    latency pair), ``<log>_<channel>_bus_load.png``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    stem = _safe(Path(report.summary["file"]).name)
    written: list[Path] = []

    def save(fig, name: str) -> None:
        path = folder / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    for bus, summary in zip(report.buses, report.summary["buses"]):
        prefix = f"{stem}_{_safe(summary['channel'] or 'bus')}"
        ids = summary["ids"]
        series = bus.series["ids"]
        names = {e["id"]: (e["name"] or "not in DBC") for e in ids}
        with_data = [e["id"] for e in ids if len(series[e["id"]]["interval"])]
        for key in with_data:
            s = series[key]
            dt = s["interval"] * 1e6
            fig, ax = plt.subplots(figsize=(7, 4))
            lo, hi = float(dt.min()), float(dt.max())
            cut = 1.2 * float(np.percentile(dt, 99.9))
            if s["period"]:
                cut = max(cut, 1.5 * s["period"] * 1e6)
            beyond = int((dt > cut).sum()) if hi > cut else 0
            hi = min(hi, cut)
            bins = np.linspace(lo, hi if hi > lo else lo + 1.0, 120)
            ax.hist(np.minimum(dt, bins[-1]), bins=bins, color="tab:blue")
            ax.set_yscale("log")
            if s["period"]:
                ax.axvline(s["period"] * 1e6, color="tab:red", lw=1, label="nominal period")
                ax.legend()
            ax.set_xlabel("interval between frames (us)" + (
                f"; the last bin holds the {beyond} longer ones (gaps)" if beyond else ""))
            ax.set_ylabel("count (log scale)")
            ax.set_title(f"{key} {names[key]}: {len(dt)} intervals")
            ax.grid(True, alpha=0.3)
            fig.tight_layout()
            save(fig, f"{prefix}_period_hist_{key}.png")
        if with_data:
            fig, axes = plt.subplots(len(with_data), 1, figsize=(9, 2.2 * len(with_data) + 0.8),
                                     sharex=True, squeeze=False)
            t0 = bus.series["t0"]
            for ax, key in zip(axes[:, 0], with_data):
                s = series[key]
                t, y = _decimate(s["t"] - t0, s["interval"] * 1e6)
                y = np.maximum(y, 0.1)  # log axis: equal timestamps show at 0.1 us
                ax.plot(t, y, ".", ms=1.5, color="tab:blue", rasterized=True)
                if s["period"]:
                    ax.axhline(s["period"] * 1e6, color="tab:red", lw=0.8)
                lo, hi = float(y.min()), float(y.max())
                if s["period"]:
                    lo, hi = min(lo, s["period"] * 1e6), max(hi, s["period"] * 1e6)
                ax.set_ylim(lo / 1.5, hi * 1.5)  # before the log scale: no singular autoscale
                ax.set_yscale("log")
                ax.set_ylabel("us (log)")
                ax.set_title(f"{key} {names[key]}", fontsize=9, loc="left")
                ax.grid(True, alpha=0.3)
            axes[-1, 0].set_xlabel("time from the first frame (s)")
            fig.suptitle("interval between frames against time")
            fig.tight_layout()
            save(fig, f"{prefix}_period_vs_time.png")
        lat = bus.series.get("latency")
        if lat is not None and len(lat["next"]):
            fig, ax = plt.subplots(figsize=(7, 4))
            pair = summary["latency"]
            values = [("next response", lat["next"])]
            if "echo" in lat and len(lat["echo"]):
                values.append(("counter echo", lat["echo"]))
            top = max(float(np.percentile(v, 99.99)) for _, v in values) * 1e6 * 1.05
            bins = np.linspace(0.0, max(top, 1.0), 120)
            for label, v in values:
                ax.hist(np.minimum(v * 1e6, bins[-1]), bins=bins, histtype="step", lw=1.2,
                        label=f"{label} (n={len(v)})")
            ax.set_yscale("log")
            ax.set_xlabel(f"latency {pair['stimulus']} -> {pair['response']} (us; last bin "
                          f"holds everything beyond)")
            ax.set_ylabel("count (log scale)")
            ax.set_title("controller response time on the wire")
            ax.legend()
            ax.grid(True, alpha=0.3)
            fig.tight_layout()
            save(fig, f"{prefix}_latency_hist.png")
        starts, load = bus.series["load_exact"]
        if len(starts):
            fig, ax = plt.subplots(figsize=(9, 3.5))
            t0 = bus.series["t0"]
            t, y = _decimate(starts - t0, load * 100)
            ax.plot(t, y, lw=0.6, color="tab:blue", label="exact stuffing")
            _, worst = bus.series["load_worst"]
            t, y = _decimate(starts - t0, worst * 100)
            ax.plot(t, y, lw=0.4, color="tab:orange", alpha=0.6, label="worst-case stuffing")
            mean = summary["bus_load"]["exact"]["mean"]
            if np.isfinite(mean):
                ax.axhline(mean * 100, color="k", lw=0.8, ls="--", label="mean (exact)")
            window_ms = summary["bus_load"]["window_s"] * 1e3
            ax.set_xlabel("time from the first frame (s)")
            ax.set_ylabel(f"load in {window_ms:g} ms bins (%)")
            ax.set_title(f"bus load at {summary['bus_load']['bitrate'] / 1e3:g} kbit/s")
            ax.set_ylim(bottom=0)
            ax.legend(loc="upper right", fontsize=8)
            ax.grid(True, alpha=0.3)
            fig.tight_layout()
            save(fig, f"{prefix}_bus_load.png")
    return written

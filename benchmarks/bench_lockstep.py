"""Lockstep ``hil run`` speed against real time, and its start-up, with MIL as the baseline.

``hil run --clock lockstep --test 1`` over python-can's udp_multicast (in a private network
namespace when there is no vcan0, as on these machines), as a subprocess:

- ``startup_s``: from the process start to the summary's "both heartbeats seen" line (imports,
  the namespace re-exec, the bus, both node processes up);
- ``heartbeats_after_s``: what the run itself reports (from its bus opening to both heartbeats);
- ``realtime_factor``: simulated seconds per wall second once running, from the bench's records
  (its steps and the wall clock when each step's frames were sent);
- ``total_s``: the whole command, analysis and plot included.

Baseline, measured in the same rounds, alternating: the model-in-the-loop closed loop of the
same scenario (``hil.mil.simulation.run_scenario``, what ``hil simulate`` runs) in this
process: ``mil_realtime_factor``; ``lockstep_over_mil`` is the ratio (the lockstep run has the
same plant and controller plus the bus, in two processes that overlap). The same for the
CANopen profile (``--profile canopen``) once per round. And, in the same rounds, the native run
with ``HIL_JIT=on`` (the bench's plant and the predictor's model compiled: :mod:`hil.jit`;
by default a lockstep bench of 15 s or more takes the compiled plant where cached, shorter ones
and the controller Python: so the full run's 20 s shows the compiled bench, ``--quick``'s 3 s
the Python one; ``plant_engine`` says which) and MIL with ``HIL_JIT=off`` (Python; the default
takes the compiled loops from the cache): ``native_jit_on``, ``mil_python_realtime_factor``.
``floor``: two processes exchanging a lockstep step's frames and computing nothing
(:mod:`benchmarks.lockstep_floor`): the round trip no lockstep step can beat on this bus.
``native_firmware_node``: ``hil run --firmware-node`` (the controller node is the C firmware's
program), in the same rounds, right after the default run.
``firmware_node``: the bench started directly against the C firmware's program
(``hilfw-controller -i udp_multicast --lockstep``) and, alternating, against ``hil control``
(:mod:`benchmarks.lockstep_pair`): the controller's cycle out of Python, same records.
The machine's load average is recorded:
these machines are shared, and every number must be read with it.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
_HB = re.compile(r"both heartbeats seen after ([0-9.]+) s")


def _lockstep_run(out: Path, seconds: float, profile: str, jit: str = "auto",
                  extra: tuple = ()) -> dict:
    argv = [sys.executable, "-m", "hil", "run", "--clock", "lockstep", "--test", "1",
            "--duration", str(seconds), "--report-only", "--out", str(out), "--force", "--json",
            *extra]
    if profile != "native":
        argv += ["--profile", profile]
    t0 = time.monotonic()
    proc = subprocess.Popen(argv, cwd=str(ROOT), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, HIL_JIT=jit))
    startup = reported = None
    tail = []
    for line in proc.stderr:
        tail = (tail + [line])[-20:]
        m = _HB.search(line)
        if m and startup is None:
            startup = time.monotonic() - t0
            reported = float(m.group(1))
    stdout = proc.stdout.read()
    rc = proc.wait(timeout=seconds * 60 + 300)
    total = time.monotonic() - t0
    res = {"exit_code": rc, "startup_s": startup, "heartbeats_after_s": reported,
           "total_s": round(total, 3), "HIL_JIT": jit}
    try:
        summary = json.loads(stdout)
        res["plant_engine"] = summary["bench"].get("plant_engine")
        res["predictor_engine"] = summary["control"].get("predictor_engine")
    except (ValueError, KeyError, TypeError):
        pass
    bench = out / "bench.npy"
    if rc != 0 or not bench.exists():
        res["error"] = "".join(tail)[-2000:]
        return res
    b = np.load(bench, mmap_mode="r")
    b = b[b["valid"] == 1]
    b = b[b["wall_ns"] > 0]
    if len(b) > 1:
        order = np.argsort(b["cycle"], kind="stable")
        t, w = b["t"][order], np.asarray(b["wall_ns"][order], dtype=np.int64)
        wall = (w[-1] - w[0]) * 1e-9
        res["steps"] = int(len(b))
        res["run_wall_s"] = round(wall, 3)
        res["realtime_factor"] = round(float(t[-1] - t[0]) / wall, 3)
        steps = np.diff(w) * 1e-3
        res["step_us_p50"] = round(float(np.median(steps)), 1)
        res["step_us_p90"] = round(float(np.percentile(steps, 90)), 1)
        res["step_us_mean"] = round(float(steps.mean()), 1)
        res["step_split_us_p50"] = _step_split(w, out)
    return res


def _step_split(bench_wall_ns: np.ndarray, out: Path) -> dict | None:
    """Where a lockstep step goes, from the two nodes' records (one monotonic clock).

    Per controller cycle, against the bench step whose frames it answered (the last bench send
    before the controller had its frames): ``frames_to_controller`` from the bench starting to
    send the step's frames to the controller having read both (two sends, the bus, the
    controller's wake-up and decoding); ``controller_cycle`` its law and the command's send
    (the jitter log's compute time); ``command_to_next_frames`` from then to the bench starting
    to send the next step's frames (the bus, the bench's reading of the command, its
    bookkeeping and the next step's sensor frames). Medians, us; they do not add up to the
    median step exactly.
    """
    try:
        c = np.load(out / "control.npy", mmap_mode="r")
        j = np.load(out / "jitter.npy", mmap_mode="r")
        c = c[c["valid"] == 1]
        j = j[j["valid"] == 1]
        rx = np.asarray(c["wall_ns"][np.argsort(c["cycle"], kind="stable")], dtype=np.int64)
        comp = np.asarray(j["compute_ns"][np.argsort(j["cycle"], kind="stable")],
                          dtype=np.int64)
    except (OSError, KeyError, ValueError):   # no such records (the CANopen profile's differ)
        return None
    n = min(len(rx), len(comp))
    rx, comp = rx[:n], comp[:n]
    idx = np.searchsorted(bench_wall_ns, rx) - 1
    ok = (idx >= 0) & (idx + 1 < len(bench_wall_ns)) & (rx > 0)
    ok[: n // 10] = False                  # the first tenth warms up
    if ok.sum() < 100:
        return None
    idx, rx, comp = idx[ok], rx[ok], comp[ok]
    to_ctrl = (rx - bench_wall_ns[idx]) * 1e-3
    back = (bench_wall_ns[idx + 1] - rx - comp) * 1e-3
    return {"frames_to_controller": round(float(np.median(to_ctrl)), 1),
            "controller_cycle": round(float(np.median(comp)) * 1e-3, 1),
            "command_to_next_frames": round(float(np.median(back)), 1)}


def _mil(seconds: float, jit: str = "auto") -> dict:
    from bench_sim.params import load_bench_params
    from hil.control.config import load_controller_config
    from hil.mil.simulation import run_scenario

    bench, cfg = load_bench_params(), load_controller_config()
    before = os.environ.get("HIL_JIT")
    os.environ["HIL_JIT"] = jit        # read when the plant and the predictor are built
    try:
        t0 = time.perf_counter()
        res = run_scenario(bench, cfg, "test1", "n2od", seconds)
        wall = time.perf_counter() - t0
    finally:
        if before is None:
            os.environ.pop("HIL_JIT")
        else:
            os.environ["HIL_JIT"] = before
    return {"wall_s": round(wall, 3), "realtime_factor": round(seconds / wall, 3),
            "HIL_JIT": jit, "plant_engine": res.info.get("plant_engine")}


def _floor(steps: int) -> dict:
    """The bus round trip alone (benchmarks.lockstep_floor), in a private network namespace
    unless this process is in one already."""
    from hil.can.buses import netns_command

    argv = [sys.executable, "-m", "benchmarks.lockstep_floor", str(steps), "--listener"]
    if os.environ.get("HIL_NETNS") != "1":
        argv = netns_command(argv)
    res = subprocess.run(argv, cwd=str(ROOT), capture_output=True, text=True, timeout=300)
    try:
        return json.loads(res.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"error": res.stderr[-1000:]}


def _pair(seconds: float, rounds: int) -> dict:
    """The bench against the C firmware's program and against ``hil control``, started directly
    (:mod:`benchmarks.lockstep_pair`), in a private network namespace unless this process is in
    one already; built first (``make -C firmware_ref linux``)."""
    import shutil

    from hil.can.buses import netns_command
    from hil.paths import FIRMWARE

    if shutil.which("make") is None or shutil.which("cc") is None:
        return {"error": "no make or C compiler: hilfw-controller cannot be built"}
    build = subprocess.run(["make", "-C", str(FIRMWARE), "linux"], capture_output=True,
                           text=True)
    if build.returncode != 0:
        return {"error": (build.stdout + build.stderr)[-1000:]}
    with tempfile.TemporaryDirectory() as tmp:
        argv = [sys.executable, "-m", "benchmarks.lockstep_pair", str(seconds), tmp,
                str(rounds)]
        if os.environ.get("HIL_NETNS") != "1":
            argv = netns_command(argv)
        res = subprocess.run(argv, cwd=str(ROOT), capture_output=True, text=True,
                             timeout=rounds * (seconds * 120 + 300))
    try:
        runs = json.loads(res.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"error": res.stderr[-1000:]}
    out = {"note": "hil bench --clock lockstep against hilfw-controller -i udp_multicast "
                   "--lockstep (C) and against hil control --clock lockstep (Python), started "
                   "directly: no hil run around them (no frame logger); bit-identical bench "
                   "records (tests/test_firmware_udp.py)", "runs": runs}
    for kind in ("firmware", "python"):
        rows = runs.get(kind, [])
        out[kind] = {"realtime_factor": _median(rows, "realtime_factor"),
                     "step_us_p50": _median(rows, "step_us_p50"),
                     "step_us_mean": _median(rows, "step_us_mean")}
    f, p = out["firmware"]["realtime_factor"], out["python"]["realtime_factor"]
    out["firmware_over_python"] = round(f / p, 3) if f and p else None
    return out


def _median(rows: list, key: str):
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.median(vals)) if vals else None


def _split_median(rows: list) -> dict | None:
    splits = [r["step_split_us_p50"] for r in rows if r.get("step_split_us_p50")]
    if not splits:
        return None
    return {k: round(float(np.median([sp[k] for sp in splits])), 1) for k in splits[0]}


def run(quick: bool = False) -> dict:
    seconds, rounds = (3.0, 1) if quick else (20.0, 2)
    out: dict = {"scenario": "test 1, n2od", "seconds": seconds, "rounds": rounds,
                 "bus": "udp_multicast (private netns when there is no vcan0): not CAN timing",
                 "baseline": "MIL closed loop of the same scenario (hil simulate's "
                             "run_scenario), in the same rounds",
                 "loadavg": [os.getloadavg()[0]]}
    native, canopen, mil, native_jit, mil_py, floor, fw_node = [], [], [], [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            mil.append(_mil(seconds))
            native.append(_lockstep_run(Path(tmp) / f"native-{r}", seconds, "native"))
            fw_node.append(_lockstep_run(Path(tmp) / f"native-fw-{r}", seconds, "native",
                                         extra=("--firmware-node",)))
            canopen.append(_lockstep_run(Path(tmp) / f"canopen-{r}", seconds, "canopen"))
            mil_py.append(_mil(seconds, "off"))
            native_jit.append(_lockstep_run(Path(tmp) / f"native-jit-{r}", seconds, "native",
                                            "on"))
            floor.append(_floor(int(seconds * 1000)))
    out["loadavg"].append(os.getloadavg()[0])
    out["runs"] = {"native": native, "canopen": canopen, "mil": mil, "native_jit_on": native_jit,
                   "mil_python": mil_py, "floor": floor, "native_firmware_node": fw_node}
    mil_f = _median(mil, "realtime_factor")
    out["mil_realtime_factor"] = mil_f
    out["mil_python_realtime_factor"] = _median(mil_py, "realtime_factor")
    f_jit = _median(native_jit, "realtime_factor")
    f_def = _median(native, "realtime_factor")
    out["native_jit_on"] = {"realtime_factor": f_jit,
                            "startup_s": _median(native_jit, "startup_s"),
                            "step_us_p50": _median(native_jit, "step_us_p50"),
                            "step_us_mean": _median(native_jit, "step_us_mean"),
                            "step_split_us_p50": _split_median(native_jit),
                            "over_default": round(f_jit / f_def, 3) if f_jit and f_def
                            else None}
    rtts = [f["round_trip_us"]["p50"] for f in floor if "round_trip_us" in f]
    out["floor"] = {"round_trip_us_p50": float(np.median(rtts)) if rtts else None,
                    "max_realtime_factor": round(1000.0 / float(np.median(rtts)), 2)
                    if rtts else None,
                    "note": "two processes exchanging one lockstep step's frames (2 out, 1 "
                            "back) with the nodes' reader and spin, computing nothing, with a "
                            "frame logger reading beside them"}
    for name, rows in (("native", native), ("canopen", canopen),
                       ("native_firmware_node", fw_node)):
        f = _median(rows, "realtime_factor")
        out[name] = {"realtime_factor": f, "startup_s": _median(rows, "startup_s"),
                     "step_us_p50": _median(rows, "step_us_p50"),
                     "step_us_mean": _median(rows, "step_us_mean"),
                     "step_split_us_p50": _split_median(rows),
                     "heartbeats_after_s": _median(rows, "heartbeats_after_s"),
                     "total_s": _median(rows, "total_s"),
                     "lockstep_over_mil": round(f / mil_f, 3) if f and mil_f else None}
    f_fw, f_def = out["native_firmware_node"]["realtime_factor"], out["native"]["realtime_factor"]
    out["native_firmware_node"]["over_default"] = round(f_fw / f_def, 3) if f_fw and f_def \
        else None
    out["firmware_node"] = _pair(seconds, rounds + 1)   # its runs are short: one round more
    out["target_realtime_factor"] = 5.0
    return out


if __name__ == "__main__":
    print(json.dumps(run(quick=True), indent=2))

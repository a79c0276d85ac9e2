"""Lockstep with the two nodes started directly: ``hil bench --clock lockstep`` against the C
reference firmware's program (``hilfw-controller -i udp_multicast --lockstep``) and, in the same
run, against ``hil control --clock lockstep`` (the Python controller), on python-can's
udp_multicast in a private network namespace.

Run inside one (``benchmarks.bench_lockstep`` wraps it with :func:`hil.can.buses.netns_command`):
``python -m benchmarks.lockstep_pair SECONDS WORKDIR [ROUNDS]``. No ``hil run`` around them (no
frame logger, no launcher): the same two-process setup for both controllers, so the ratio shows
what taking the controller's cycle out of Python buys; the bench's records of the two are
bit-identical (tests/test_firmware_udp.py). The bench's plant is compiled (``HIL_JIT=on``), as in
a lockstep ``hil run`` of 15 s or more. Prints one JSON line: per controller the realtime factor
once running (from the bench's records), the step (us) p50 and mean, and the bench's stalls.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
GROUP = "239.74.163.2"


def _factor(record: Path) -> dict:
    b = np.load(record, mmap_mode="r")
    b = b[(b["valid"] == 1) & (b["wall_ns"] > 0)]
    b = b[np.argsort(b["cycle"], kind="stable")]
    w = np.asarray(b["wall_ns"], dtype=np.int64)
    steps = np.diff(w)[len(w) // 10:] * 1e-3          # the first tenth warms up
    wall = (w[-1] - w[len(w) // 10]) * 1e-9
    sim = float(b["t"][-1] - b["t"][len(w) // 10])
    return {"realtime_factor": round(sim / wall, 3),
            "step_us_p50": round(float(np.median(steps)), 1),
            "step_us_mean": round(float(steps.mean()), 1), "steps": int(len(b))}


def _pair(tag: str, controller: list, seconds: float, work: Path) -> dict:
    env = dict(os.environ, HIL_JIT="on")
    rec, summ = work / f"{tag}-bench.npy", work / f"{tag}-bench.json"
    bench = subprocess.Popen([sys.executable, "-m", "hil", "bench", "-i", "udp_multicast", "-c",
                              GROUP, "--clock", "lockstep", "--duration", str(seconds),
                              "--run-duration", str(seconds), "--record", str(rec),
                              "--summary", str(summ)], cwd=ROOT, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ctrl = subprocess.Popen(controller, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        _, err = bench.communicate(timeout=seconds * 60 + 120)
    except subprocess.TimeoutExpired:
        bench.kill()
        _, err = bench.communicate()
    if ctrl.poll() is None:
        ctrl.send_signal(signal.SIGTERM)
    try:
        ctrl.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        ctrl.kill()
        ctrl.communicate()
    if bench.returncode != 0 or not rec.exists():
        return {"error": err[-1500:]}
    res = _factor(rec)
    summary = json.loads(summ.read_text())
    res["lockstep_stalls"] = summary.get("lockstep_stalls")
    res["plant_engine"] = summary.get("plant_engine")
    return res


def main(seconds: float, work: Path, rounds: int = 1) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    params = work / "params.txt"
    subprocess.run([sys.executable, "-m", "hil", "firmware", "params", "--test", "1", "--out",
                    str(params)], cwd=ROOT, check=True, capture_output=True)
    exe = ROOT / "firmware_ref" / "build" / "hilfw-controller"
    firmware = [str(exe), "--params", str(params), "-i", "udp_multicast", "--lockstep",
                "--duration", str(seconds + 60), "--arm-timeout", "60", "--quiet"]
    python = [sys.executable, "-m", "hil", "control", "-i", "udp_multicast", "-c", GROUP,
              "--clock", "lockstep", "--test", "1", "--duration", str(seconds + 60)]
    out: dict = {"seconds": seconds, "rounds": rounds, "firmware": [], "python": []}
    for r in range(rounds):      # alternating: the machine's speed drifts
        out["firmware"].append(_pair(f"fw{r}", firmware, seconds, work))
        time.sleep(0.5)
        out["python"].append(_pair(f"py{r}", python, seconds, work))
        time.sleep(0.5)
    return out


if __name__ == "__main__":
    print(json.dumps(main(float(sys.argv[1]), Path(sys.argv[2]),
                          int(sys.argv[3]) if len(sys.argv) > 3 else 1)))

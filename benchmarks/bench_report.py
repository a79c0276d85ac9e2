"""`hil report` speed: frames per second parsed and analysed, against python-can's LogReader.

A candump -L log of encoder, pressure and valve-command frames (1 kHz each, jitter, random drops,
valid E2E counters and CRCs; 2 million frames, about 11 minutes of a HIL run; 200 000 with
--quick) is generated in a temporary folder. Measured in the same run, on the same file:

* baseline: iterating ``can.LogReader`` over the file (reading only, no analysis at all);
* ours: :func:`hil.report.logs.read_log` (parse) and the whole report
  (:func:`hil.report.report.build_report`: parse + every statistic, latency pairing, exact
  bit stuffing and bus load). The ratio is baseline time / our time (> 1: faster).

Each is timed ``repeats`` times and the best is kept (the machine is shared: the best time is
the least disturbed); python-can's pass twice (it takes ~10 s in the full size).
"""
from __future__ import annotations

import tempfile
from pathlib import Path

from benchmarks import best_time


def run(quick: bool = False) -> dict:
    import can

    from hil.paths import DBC_FILE
    from hil.report.logs import read_log
    from hil.report.report import build_report
    from hil.report.specs import load_specs
    from hil.report.synth import synth_bulk, write_candump_fast

    frames = 200_000 if quick else 2_000_000
    specs = load_specs(DBC_FILE)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "bench.log"
        traffic = synth_bulk(frames)
        write_candump_fast(path, traffic.timestamp, traffic.can_id, traffic.data)
        n = len(traffic.timestamp)
        size = path.stat().st_size
        del traffic

        def python_can():
            count = 0
            for _ in can.LogReader(str(path)):
                count += 1
            assert count == n

        def parse():
            assert len(read_log(path)) == n

        def report():
            build_report(path, specs, use_jitter_log=False)

        t_pycan = best_time(python_can, 2)
        t_parse = best_time(parse, 3)
        t_report = best_time(report, 3)
    return {
        "baseline": "iterating python-can's can.LogReader over the same candump -L file "
                    "(no analysis), same run",
        "frames": n,
        "file_mb": round(size / 1e6, 1),
        "python_can_logreader_s": round(t_pycan, 3),
        "python_can_frames_per_s": round(n / t_pycan),
        "parse_s": round(t_parse, 3),
        "parse_frames_per_s": round(n / t_parse),
        "report_s": round(t_report, 3),
        "report_frames_per_s": round(n / t_report),
        "parse_speedup_vs_logreader": round(t_pycan / t_parse, 2),
        "report_speedup_vs_logreader": round(t_pycan / t_report, 2),
        "target": "report_speedup_vs_logreader >= 5",
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))

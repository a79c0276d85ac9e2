"""Benchmarks of the toolkit. Run ``python -m benchmarks [NAME ...] [--json] [--quick]``.

Each benchmark is a module ``benchmarks/bench_<name>.py`` with a function
``run(quick: bool) -> dict``. The dict holds the measured numbers and, under ``"baseline"``, what
they are compared with (measured in the same run: these machines are shared and noisy, so results
are reported as ratios against a baseline, never as absolute timed assertions).
"""

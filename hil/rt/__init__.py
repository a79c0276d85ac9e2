"""Real-time building blocks of the HIL processes.

- :mod:`hil.rt.clocks`: the ``realtime`` clock (absolute 1 ms deadlines, sleep then spin) and the
  ``lockstep`` clock (simulated time, advanced by the bus); registry ``make_clock(name, period)``.
- :mod:`hil.rt.jitter`: the timing-jitter logger (one record per cycle, preallocated, memory-mapped
  file) and its summary (p50/p99/p99.9/max).
- :mod:`hil.rt.states`: node states (INIT, RUN, FAULT, STOPPED), fault codes (as in the DBC) and the
  controller's watchdog / state machine.
- :mod:`hil.rt.sched`: the ``--rt`` helper (SCHED_FIFO, CPU affinity, mlockall, gc.freeze) that
  reports what was granted.
"""

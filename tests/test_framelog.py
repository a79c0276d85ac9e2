"""hil.run.framelog.TimestampOrderedWriter: the run's frame log in receive-timestamp order."""
import can
import pytest

from hil.report.logs import read_log
from hil.run.framelog import TimestampOrderedWriter


class Collect(can.Listener):
    def __init__(self):
        self.frames, self.stopped = [], False

    def on_message_received(self, msg):
        self.frames.append(msg)

    def stop(self):
        self.stopped = True


def frame(ts, arb=0x30, tag=0):
    return can.Message(timestamp=ts, arbitration_id=arb, data=bytes([tag]), is_extended_id=False)


def test_frames_queued_out_of_stamp_order_are_written_in_order():
    out = Collect()
    w = TimestampOrderedWriter(out, window_s=0.010)
    # as seen in a lockstep log: 0x701 stamped 1 us before 0x030, queued after it
    arrivals = [frame(1.000000, 0x30, 1), frame(0.999999, 0x701, 2), frame(1.000030, 0x31, 3)]
    for m in arrivals:
        w.on_message_received(m)
    assert out.frames == []          # all within the window: kept back
    w.stop()
    assert out.stopped
    assert [m.data[0] for m in out.frames] == [2, 1, 3]
    assert w.reordered == 1 and w.late == 0


def test_a_frame_is_written_once_the_window_of_newer_frames_passed():
    out = Collect()
    w = TimestampOrderedWriter(out, window_s=0.010)
    for k in range(30):   # 1 ms apart
        w.on_message_received(frame(k * 1e-3, tag=k))
    # frames up to 29 ms - 10 ms = 19 ms are out, the last 10 ms kept back
    assert [m.data[0] for m in out.frames] == list(range(20))
    w.flush()
    assert [m.data[0] for m in out.frames] == list(range(30))
    assert w.reordered == 0 and w.late == 0


def test_equal_timestamps_keep_their_arrival_order():
    out = Collect()
    w = TimestampOrderedWriter(out)
    for k in range(10):
        w.on_message_received(frame(5.0, tag=k))
    w.stop()
    assert [m.data[0] for m in out.frames] == list(range(10))
    assert w.reordered == 0


def test_a_frame_older_than_what_was_written_is_written_and_counted_late():
    out = Collect()
    w = TimestampOrderedWriter(out, window_s=0.010)
    w.on_message_received(frame(1.000, tag=1))
    w.on_message_received(frame(1.050, tag=2))      # writes 1.000
    w.on_message_received(frame(0.990, tag=3))      # older than 1.000, already written
    w.stop()
    assert [m.data[0] for m in out.frames] == [1, 3, 2]
    assert w.late == 1


@pytest.mark.parametrize("seed", range(5))
def test_shuffled_within_the_window_gives_a_log_without_backwards_timestamps(tmp_path, seed):
    """Written through python-can's candump writer and read back by hil report's reader: no
    backwards issue, every frame once."""
    import numpy as np

    rng = np.random.default_rng(seed)
    stamps = np.arange(2000) * 1e-3 / 3 + 1.7e9
    order = np.argsort(stamps + rng.uniform(0, 2e-3, stamps.size))   # arrival jitter < window
    path = tmp_path / "frames.log"
    w = TimestampOrderedWriter(can.Logger(str(path), channel="vcan0"))
    for k in order:
        w.on_message_received(frame(float(stamps[k]), 0x30, int(k) % 256))
    w.stop()
    assert w.reordered > 0 and w.late == 0
    log = read_log(path)
    assert log.issue_counts.get("backwards", 0) == 0
    assert len(log.timestamp) == stamps.size
    assert np.all(np.diff(log.timestamp) >= 0)


def test_a_reader_error_writes_what_was_kept_back():
    out = Collect()       # like python-can's writers: no on_error of its own
    w = TimestampOrderedWriter(out)
    for k in range(5):
        w.on_message_received(frame(1.0 + k * 1e-3, tag=k))
    assert out.frames == []
    w.on_error(OSError("socket closed"))
    assert [m.data[0] for m in out.frames] == list(range(5))

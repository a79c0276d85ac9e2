"""firmware_ref's controller program on python-can's udp_multicast bus, inside a private network
namespace the test creates (tests/firmware_udp_guest.py): its datagrams are python-can's own
layout byte for byte, and in lockstep against `hil bench` it gives the bench the very records the
Python controller gives it. Needs root and a C compiler; skipped otherwise (HIL_REQUIRE_NETNS=1:
fails instead)."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from bench_sim.process import BENCH_RECORD
from hil.can.buses import netns_available, netns_command
from hil.can.frames import load_codecs
from hil.paths import FIRMWARE
from hil.rt.mapped import load_records

pytestmark = [pytest.mark.netns, pytest.mark.slow,
              pytest.mark.skipif(shutil.which("make") is None or shutil.which("cc") is None,
                                 reason="needs make and a C compiler")]
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SECONDS = 2.0

_ok, _why = netns_available()
if not _ok:
    if os.environ.get("HIL_REQUIRE_NETNS") == "1":
        raise RuntimeError(f"HIL_REQUIRE_NETNS=1 but no private network namespace: {_why}")
    pytest.skip(f"no private network namespace: {_why}", allow_module_level=True)


@pytest.fixture(scope="module")
def guest(tmp_path_factory):
    build = subprocess.run(["make", "-C", str(FIRMWARE), "linux"], capture_output=True,
                           text=True)
    assert build.returncode == 0, build.stdout + build.stderr
    work = tmp_path_factory.mktemp("firmware-udp")
    res = subprocess.run(netns_command([sys.executable,
                                        os.path.join(ROOT, "tests", "firmware_udp_guest.py"),
                                        ROOT, str(work), str(SECONDS)]),
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1]), work


def test_datagrams_are_python_cans_layout(guest):
    out, _ = guest
    heartbeat_id = load_codecs().controller_heartbeat.frame_id
    assert len(out["layout"]) == 3, out
    for d in out["layout"]:
        assert d == {"id": heartbeat_id, "dlc": 8, "extended": False, "repacked_equal": True,
                     "fast_decoder": True, "crc_ok": True}


def test_datagrams_of_another_layout_are_counted_and_ignored(guest):
    """Garbage, a truncated or extended datagram, a remote frame, an FD frame, a channel name:
    each one counted as undecodable, none taken for a frame."""
    out, _ = guest
    assert out["malformed_sent"] == 6
    assert "udp_multicast: undecodable datagrams 6," in out["layout_stderr"], out
    assert "pressure accepted 0 rejected 0" in out["layout_stderr"]


def test_lockstep_firmware_gives_the_bench_the_python_controllers_records(guest):
    out, work = guest
    steps = int(SECONDS * 1000)
    fw, py = out["firmware"], out["python"]
    assert fw["bench_rc"] == 0 and py["bench_rc"] == 0, out
    assert fw["controller_rc"] == 0, fw["controller_stderr"]
    assert f"cycles {steps}," in fw["controller_stderr"]
    assert "undecodable datagrams 0," in fw["controller_stderr"]
    for tag in ("fw", "py"):
        summary = json.loads((work / f"{tag}-bench.json").read_text())
        assert summary["steps"] == steps and summary["lockstep_stalls"] == 0, summary
        frames = summary["valve_command_frames"]
        assert frames["accepted"] == steps, frames
        assert sum(frames.values()) == steps, frames    # none rejected for any reason
    rec = {tag: load_records(work / f"{tag}-bench.npy", BENCH_RECORD, "bench record")
           for tag in ("fw", "py")}
    a, b = (r[np.argsort(r["cycle"], kind="stable")] for r in (rec["fw"], rec["py"]))
    assert len(a) == len(b) == steps
    moving = a["t"] > 0.1
    assert np.ptp(a["y"][moving]) > 0.03    # test 1's sine, tracked (60 mm peak to peak)
    for field in BENCH_RECORD.names:
        if field in ("wall_ns", "_pad"):
            continue
        assert np.array_equal(a[field], b[field], equal_nan=True), field


def test_lockstep_firmware_writes_the_python_controllers_records_and_summary(guest):
    """--signals/--jitter/--summary: numpy reads the C program's files as exactly hil control's
    layouts, every deterministic field equal to the Python controller's in the same lockstep run,
    and its summary has the same events and frame counts."""
    from hil.node.control_node import CONTROL_RECORD
    from hil.rt import jitter

    _, work = guest
    steps = int(SECONDS * 1000)
    for name, dtype in (("control", CONTROL_RECORD), ("jitter", jitter.RECORD)):
        raw = {tag: np.load(work / f"{tag}-{name}.npy", mmap_mode="r") for tag in ("fw", "py")}
        assert raw["fw"].dtype == raw["py"].dtype == dtype, name
        a, b = (load_records(work / f"{tag}-{name}.npy", dtype) for tag in ("fw", "py"))
        assert len(a) >= steps, (name, len(a))
        n = min(len(a), len(b))
        skip = {"wall_ns", "_pad", "compute_ns", "send_ns", "wake_ns"} if name == "jitter" \
            else {"wall_ns", "_pad"}
        for field in dtype.names:
            if field in skip:
                continue
            assert np.array_equal(a[field][:n], b[field][:n], equal_nan=True), (name, field)
    sig = load_records(work / "fw-control.npy", CONTROL_RECORD)
    run = sig["state"] == 1
    assert run.sum() >= steps - 100 and np.ptp(sig["y_meas"][run]) > 0.03
    fw, py = (json.loads((work / f"{tag}-control.json").read_text()) for tag in ("fw", "py"))
    assert fw["program"] == "hilfw-controller" and fw["error"] is None
    assert fw["supervisor"]["events_unrecorded"] == 0
    keys = ("cycle", "from", "to", "fault", "detail", "time_s")
    assert [{k: e[k] for k in keys} for e in fw["supervisor"]["events"]] == \
        [{k: e[k] for k in keys} for e in py["supervisor"]["events"]]
    assert [e["to"] for e in fw["supervisor"]["events"]] == ["RUN", "STOPPED"]
    for frame in ("EncoderPosition", "ChamberPressures", "BenchHeartbeat"):
        for key in ("accepted", "lost", "bad_crc", "stale"):
            assert fw["frames"][frame][key] == py["frames"][frame][key], (frame, key)
    assert fw["rejects_by_reason"] == {k: v for k, v in py["rejects_by_reason"].items()
                                       if k != "error_frames"}
    assert fw["last_command_v"] == 0.0 and fw["last_enable"] == 0
    assert fw["cycles"] == fw["frames"]["ChamberPressures"]["accepted"]

"""`hil run --firmware-node`: the C firmware's program as the run's controller node.

Lockstep over python-can's udp_multicast in the private network namespace `hil run` makes (root
needed; skipped otherwise unless HIL_REQUIRE_NETNS=1): the same run with `hil control` and with
the program gives the same tracking and estimation numbers to the last bit (bit-identical commands
in lockstep), the same fault sequence, and the run folder the report tools read. Flags that
exclude it exit 2 before anything starts.
"""
import json
import os
import shutil

import numpy as np
import pytest
from hil_helpers import run_hil_command as hil

from hil.can.buses import netns_available
from hil.node.control_node import CONTROL_RECORD
from hil.rt import jitter
from hil.rt.mapped import load_records

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("make") is None or shutil.which("cc") is None,
                                 reason="needs make and a C compiler")]
FAULT = "drop,frame=EncoderPosition,start_s=1.2,duration_s=0.01"


def _netns():
    ok, why = netns_available()
    if not ok:
        if os.environ.get("HIL_REQUIRE_NETNS") == "1":
            raise RuntimeError(f"HIL_REQUIRE_NETNS=1 but no private network namespace: {why}")
        pytest.skip(f"no private network namespace: {why}")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    _netns()
    work = tmp_path_factory.mktemp("fw-node")
    out = {}
    for tag, extra in (("program", ["--firmware-node"]), ("python", [])):
        res = hil("run", "--json", "--clock", "lockstep", "--duration", "2", "--fault", FAULT,
                  "--report-only", "--out", str(work / tag), *extra)
        assert res.returncode == 0, res.stderr[-3000:]
        out[tag] = json.loads(res.stdout)
    return out, work


def test_program_node_tracks_exactly_as_hil_control(runs):
    out, _ = runs
    prog, py = out["program"], out["python"]
    assert prog["run"]["firmware_node"].endswith("hilfw-controller")
    assert py["run"]["firmware_node"] is None
    assert prog["verdict"]["exit_code"] == 0 and prog["failures"] == []
    assert prog["control"]["program"] == "hilfw-controller" and prog["control"]["error"] is None
    for key in ("max_position_error_m", "max_true_position_error_m", "rms_position_error_m",
                "max_velocity_estimation_error_m_s", "max_acceleration_estimation_error_m_s2",
                "max_velocity_error_vs_reference_m_s", "cycles_used"):
        assert prog["errors"][key] == py["errors"][key], key
    # RUN with trajectory time >= 1 s: the re-arm after the fault restarts the reference
    assert prog["errors"]["cycles_used"] > 100
    assert 0.0 < prog["errors"]["max_position_error_m"] < 0.5e-3
    # The same supervisor events: the dropped encoder frames trip ENCODER_TIMEOUT in both, at the
    # same cycle, and both recover automatically (a simulator bus: recovery auto)
    keys = ("cycle", "from", "to", "fault")
    events = [[{k: e[k] for k in keys} for e in s["control"]["supervisor"]["events"]]
              for s in (prog, py)]
    assert events[0] == events[1]
    assert [e["fault"] for e in events[0] if e["to"] == "FAULT"] == ["ENCODER_TIMEOUT"]
    assert prog["control"]["commands_sent"] == py["control"]["commands_sent"]
    assert prog["control"]["last_command_v"] == 0.0 and prog["control"]["last_enable"] == 0
    # the bench saw every command, none rejected
    frames = prog["bench"]["valve_command_frames"]
    assert frames["accepted"] == sum(frames.values())


def test_program_node_run_folder_is_complete(runs):
    """The files the report, the plots and the live view read, from the program."""
    out, work = runs
    prog = out["program"]
    sig = load_records(work / "program" / "control.npy", CONTROL_RECORD)
    assert len(sig) == prog["control"]["cycles"]
    assert np.array_equal(sig["cycle"], np.arange(len(sig)))
    log = jitter.load(work / "program" / "jitter.npy")
    assert len(log) == len(sig) and np.all(log["overrun"] == 0)
    t = prog["control"]["timing"]
    assert t["clock"].startswith("lockstep") and t["cycles"] == len(log)
    assert (work / "program" / "summary.png").stat().st_size > 10_000
    assert (work / "program" / "hilfw-params.txt").read_text().startswith("#")
    rep = hil("report", str(work / "program"), "--json")
    assert rep.returncode == 0, rep.stderr[-2000:]
    assert json.loads(rep.stdout)["reports"][0]["lockstep"]


@pytest.mark.parametrize("extra, words", [
    (["--firmware"], "--firmware-node and --firmware"),
    (["--profile", "canopen"], "native profile, not --profile canopen"),
    (["-i", "virtual"], "speaks udp_multicast and socketcan, not 'virtual'"),
])
def test_flags_that_exclude_the_program_exit_2_before_anything_starts(tmp_path, extra, words):
    res = hil("run", "--firmware-node", "--clock", "lockstep", "--duration", "1",
              "--out", str(tmp_path / "run"), *extra)
    assert res.returncode == 2, res.stderr[-2000:]
    assert words in res.stderr
    assert not (tmp_path / "run").exists()

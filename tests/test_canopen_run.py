"""`hil run --profile canopen`: the whole profile as a user runs it (two processes on
udp_multicast in a private namespace when root, else the virtual bus), against the native
profile's tracking, in lockstep and in real time, and `hil report` on its folder."""
from __future__ import annotations

import json

import pytest
from hil_helpers import run_hil_command as hil

pytestmark = pytest.mark.slow


def run_json(tmp_path, name, *args):
    res = hil("run", "--json", "--out", str(tmp_path / name), *args)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout)


@pytest.mark.parametrize("test", ["1", "2"])
def test_lockstep_tracking_within_10_percent_of_native(tmp_path, test):
    native = run_json(tmp_path, "native", "--clock", "lockstep", "--test", test)
    co = run_json(tmp_path, "canopen", "--clock", "lockstep", "--test", test,
                  "--profile", "canopen")
    e_native = native["errors"]["max_position_error_m"]
    e_co = co["errors"]["max_position_error_m"]
    assert co["errors"]["cycles_used"] == native["errors"]["cycles_used"] == 3001
    assert abs(e_co - e_native) <= 0.10 * e_native, (e_co, e_native)
    assert [ev["to"] for ev in co["control"]["supervisor"]["events"]] == ["RUN", "STOPPED"]
    assert co["run"]["profile"] == "canopen" and co["bench"]["profile"] == "canopen"
    c = co["control"]["canopen"]
    assert c["valve_final_state"] == "DISABLED" and c["emcy"] == []
    assert co["bench"]["valve_state_at_end"] == "DISABLED"
    assert co["bench"]["lockstep_stalls"] == 0 and co["control"]["lockstep_stalls"] == 0
    frames = co["control"]["frames"]
    assert all(frames[k]["missed"] == 0 for k in ("encoder:TPDO1", "pressures:TPDO1"))


#: A realtime run whose loop overran more than this share of its cycles ran on a machine that
#: could not give a 1 ms loop its time (2784 of about 10,000 on one CI run; 0.2-0.4 % beside three
#: CPU-bound processes on a 2-core machine).
STARVED_OVERRUN_SHARE = 0.05


def _skip_if_starved(res, run_dir) -> None:
    """A run that never armed because a FAULT held from before arming, on a loop that overran more
    than :data:`STARVED_OVERRUN_SHARE` of its cycles, measured nothing of the profile: skip,
    with the numbers. Any other failure fails."""
    if res.returncode == 0 or "FAULT before arming" not in res.stderr:
        return
    from hil.rt import jitter

    try:
        log = jitter.load(run_dir / "jitter.npy")
    except (OSError, ValueError) as exc:
        pytest.fail(f"the run failed and its jitter log is unreadable ({exc}): "
                    + res.stderr[-2000:])
    share = float(log["overrun"].sum()) / max(len(log), 1)
    if share > STARVED_OVERRUN_SHARE:
        pytest.skip(f"the machine starved the 1 ms loop: {int(log['overrun'].sum())} of "
                    f"{len(log)} cycles overran ({share:.0%}), and a FAULT before arming held "
                    "(" + res.stderr.strip().splitlines()[-1][:300] + ")")


def test_realtime_rt_run_and_its_report(tmp_path):
    # --report-only: this test checks the realtime run and its report; tracking is judged on
    # the lockstep runs above (a loaded machine can trip the realtime loop: issue 10).
    args = ("--profile", "canopen", "--rt", "--duration", "3", "--report-only")
    res = hil("run", "--json", "--out", str(tmp_path / "rt"), *args)
    _skip_if_starved(res, tmp_path / "rt")
    assert res.returncode == 0, res.stderr[-3000:]
    s = json.loads(res.stdout)
    c = s["control"]
    assert c["cycles"] >= 2900, c["cycles"]            # 3 s armed + arming, at 1 kHz
    assert c["canopen"]["startup_error"] is None
    assert c["canopen"]["startup"]["sdo_writes"] > 50
    # the safe state at the end: the valve DISABLED (or faulted, e.g. by a late RPDO on this
    # loaded machine), the spool centred at the bench
    assert c["canopen"]["valve_final_state"] in ("DISABLED", "FAULT_DISABLED"), \
        (c["canopen"], s["bench"])
    assert 1 <= c["canopen"]["final_syncs_sent"] <= 101
    assert c["last_command_v"] == 0.0 and c["last_enable"] == 0
    from bench_sim.process import BENCH_RECORD
    from hil.rt.mapped import load_records

    truth = load_records(tmp_path / "rt" / "bench.npy", BENCH_RECORD, "bench")
    assert truth["u"][-1] == 0.0
    # Every SYNC sent is either seen by the bench or counted missed from the counter's gaps
    # (udp_multicast drops datagrams of a receive queue a descheduled bench left full). The
    # first SYNC may precede the bench's first one by the arming; the SYNCs of the end (sent
    # until the valve reports DISABLED, see _finish) and the one before may be in flight.
    b = s["bench"]
    in_flight = c["canopen"]["final_syncs_sent"] + 1
    assert 0 <= c["canopen"]["sync_sent"] - (b["syncs"] + b["syncs_missed"]) <= in_flight, \
        (b, c["canopen"])
    assert b["syncs_missed"] <= 0.05 * c["canopen"]["sync_sent"], b
    # SYNCs the bench handled too late to sample are counted (they are among "syncs"), with
    # the longest arrival-to-handling lag, never answered as if they were new
    assert 0 <= b["syncs_stale"] <= b["syncs"]
    assert 0 < b["sync_lag_max_s"] < 1.0
    res = hil("report", str(tmp_path / "rt"), "--json")
    assert res.returncode == 0, res.stderr[-2000:]
    rep = json.loads(res.stdout)["reports"][0]
    v = rep["canopen"]
    assert rep["profile"] == "canopen" and not rep["lockstep"]
    assert v["sync"]["count"] >= 2900
    assert v["sync"]["interval_s"]["p50"] == pytest.approx(1e-3, abs=0.1e-3)
    assert v["sync"]["counter"]["skipped"] == 0 and v["sync"]["counter"]["repeated"] == 0
    for cob in ("0x190", "0x1A0", "0x1B0"):
        assert 0 < v["sync_to_tpdo_s"][cob]["p50"] < 1e-3
    assert 0 < v["tpdo_to_rpdo_s"]["p50"] < 1e-3
    assert {h["name"] for h in v["heartbeats"].values()} == {"manager", "encoder", "valve",
                                                             "pressures"}

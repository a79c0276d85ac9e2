"""The real Linux CAN stack, booted under QEMU: vcan0, python-can socketcan, can-utils, can-gw.

One boot for the whole module (tests/vm/guest/smoke.py); each test asserts one finding.
"""
from __future__ import annotations

import pytest

from vmtools import run_guest_script

ARPHRD_CAN = 280
IFF_UP = 0x1


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    data, _ = run_guest_script("smoke.py", tmp_path_factory.mktemp("vm_smoke"), timeout=300)
    return data


def _no_error(smoke, name):
    assert name not in smoke["errors"], smoke["errors"].get(name)


def test_guest_script_completed(smoke):
    assert smoke["_vm"]["returncode"] == 0, smoke["_vm"]
    assert smoke["errors"] == {}


def test_vcan_links_exist_and_are_up(smoke):
    _no_error(smoke, "links")
    links = smoke["links"]
    assert links["kernel"].startswith("6.")
    assert links["af_can_proc"]
    for name in ("vcan0", "vcan1"):
        assert links[name]["exists"], name
        assert links[name]["type"] == ARPHRD_CAN
        assert links[name]["flags"] & IFF_UP
        assert links[name]["mtu"] == 72  # CAN FD capable vcan (CANFD_MTU)


def test_python_can_socketcan_round_trip(smoke):
    _no_error(smoke, "python_can")
    pc = smoke["python_can"]
    assert pc["received_id"] == 0x030
    assert pc["received_data"] == pc["sent_data"]
    assert pc["crc_ok"]
    assert pc["filtered_out_other_id"], "kernel can_filters let 0x0AA through"
    assert pc["channel"] == "vcan0"
    # Kernel timestamp (SO_TIMESTAMPNS) of our own frame, after we stamped the send time.
    assert 0.0 <= pc["timestamp_after_send_s"] < 5.0


def test_candump_logs_every_cangen_frame(smoke):
    _no_error(smoke, "can_utils")
    cu = smoke["can_utils"]
    assert cu["candump_ready"] and cu["candump_saw_end"]
    assert cu["cangen_rc"] == 0
    assert cu["candump_cangen_lines"] == 50
    assert cu["logreader_cangen_frames"] == 50
    assert cu["logreader_increment_ok"]
    assert cu["candump_first_line"].split()[1] == "vcan0"


def test_python_can_receives_cangen(smoke):
    cu = smoke["can_utils"]
    assert cu["python_can_received"] == 50
    assert cu["python_can_ids"] == [0x123]
    assert cu["python_can_dlcs"] == [8]


def test_hil_buses_picks_socketcan_vcan0_on_a_real_kernel(smoke):
    _no_error(smoke, "hil_buses")
    hb = smoke["hil_buses"]
    assert hb["usable"] and hb["up"] and hb["kind"] == "vcan"
    assert (hb["plan_interface"], hb["plan_channel"], hb["plan_source"]) == \
        ("socketcan", "vcan0", "default")
    assert hb["opened"] == "SocketcanBus"


def test_can_gw_forwards_vcan0_to_vcan1(smoke):
    _no_error(smoke, "gateway")
    gw = smoke["gateway"]
    if not gw["available"]:
        pytest.skip("can-gw module or cangw tool not available in the guest")
    assert gw["cangw_rc"] == 0, gw["cangw_err"]
    assert gw["forwarded_id"] == 0x321
    assert gw["forwarded_data"] == "cafe"

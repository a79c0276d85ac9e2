"""Bus selection, python-can configuration, the fallback chain, and round trips over real buses.

The two-process round trip runs python-can's udp_multicast inside a network namespace this test
creates (never outside it). It is skipped when that is impossible (not root, no unshare) unless
HIL_REQUIRE_NETNS=1, which turns the skip into a failure.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time

import can
import pytest
from click.testing import CliRunner

from hil.can import buses
from hil.errors import UserInputError
from hil.can.frames import load_codecs
from hil.can.guard import Dispatcher, FrameGuard

from hil import cli

CODECS = load_codecs()


@pytest.fixture
def clean_can_config(monkeypatch, tmp_path):
    """No python-can configuration from the environment or the home directory."""
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG", buses.NETNS_ENV):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(can.util, "CONFIG_FILES", ["~/.canrc"])
    monkeypatch.setattr(can, "rc", {})
    return tmp_path


def require_netns():
    ok, reason = buses.netns_available()
    if not ok:
        if os.environ.get("HIL_REQUIRE_NETNS") == "1":
            pytest.fail(f"HIL_REQUIRE_NETNS=1 but no private network namespace: {reason}")
        pytest.skip(f"no private network namespace here: {reason}")


# --- selection -------------------------------------------------------------------------------


def test_unknown_interface_lists_python_can_interfaces(clean_can_config):
    with pytest.raises(UserInputError) as info:
        buses.select_bus("pcann", "x")
    text = str(info.value)
    assert "--interface: unknown CAN interface 'pcann'" in text
    for name in ("pcan", "kvaser", "socketcan", "slcan", "gs_usb", "udp_multicast", "virtual"):
        assert name in text


def test_flags_are_used_as_given_with_extra_options(clean_can_config):
    plan = buses.select_bus("pcan", "PCAN_USBBUS1", bitrate=1_000_000)
    assert (plan.interface, plan.channel, plan.source) == ("pcan", "PCAN_USBBUS1", "flags")
    assert plan.kwargs == {"bitrate": 1_000_000}
    assert plan.physical and not plan.test_aid and not plan.needs_netns
    can0 = buses.select_bus("socketcan", "can0")
    assert can0.physical and "physical interface" in can0.message
    assert not buses.select_bus("socketcan", "vcan0").physical
    assert buses.select_bus(channel="can1").describe() == "socketcan:can1"
    assert buses.select_bus("virtual").channel == buses.VIRTUAL_CHANNEL


def test_environment_configuration_is_honoured_without_flags(clean_can_config, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    plan = buses.select_bus()
    assert (plan.interface, plan.channel, plan.source) == ("virtual", "from-env",
                                                           "python-can config")
    assert "test aid" in plan.message


def test_canrc_is_honoured_without_flags(clean_can_config):
    (clean_can_config / ".canrc").write_text(
        "[default]\ninterface = kvaser\nchannel = 0\nbitrate = 500000\n")
    plan = buses.select_bus()
    assert (plan.interface, plan.channel, plan.source) == ("kvaser", 0, "python-can config")
    assert plan.kwargs["bitrate"] == 500000
    # A flag for the channel keeps the configured interface (python-can's own merge rule).
    assert buses.select_bus(channel=1).describe() == "kvaser:1"


def test_canrc_with_an_unknown_interface_is_a_user_error(clean_can_config):
    (clean_can_config / ".canrc").write_text("[default]\ninterface = nosuchcan\n")
    with pytest.raises(UserInputError, match="nosuchcan"):
        buses.select_bus()


def test_fallback_chain_on_this_machine(clean_can_config):
    status = buses.vcan_status()
    plan = buses.select_bus()
    if status.usable:
        assert plan.describe() == "socketcan:vcan0" and plan.source == "default"
        return
    ok, _ = buses.netns_available()
    assert plan.source == "fallback"
    assert "test aid" in plan.message and "no arbitration" in plan.message
    assert status.short_reason() in plan.message
    if ok:
        assert plan.interface == "udp_multicast" and plan.needs_netns
        assert plan.channel == buses.MULTICAST_GROUP and plan.kwargs["fd"] is False
    else:
        assert plan.interface == "virtual" and plan.single_process


def test_fallback_chain_each_step(clean_can_config, monkeypatch):
    """Each step of the chain, with the detection results replaced by fixed ones."""
    usable = buses.VcanStatus("vcan0", True, "ok", True, "vcan", True)
    missing = buses.VcanStatus("vcan0", False, "the kernel has no SocketCAN: socket(AF_CAN, "
                               "SOCK_RAW, CAN_RAW) failed with errno 97 (EAFNOSUPPORT, x)",
                               False, None, False)
    monkeypatch.setattr(buses, "vcan_status", lambda channel="vcan0": usable)
    assert buses.select_bus().describe() == "socketcan:vcan0"
    monkeypatch.setattr(buses, "vcan_status", lambda channel="vcan0": missing)
    monkeypatch.setattr(buses, "netns_available", lambda: (True, "ok"))
    monkeypatch.setattr(buses, "in_private_netns", lambda: False)
    plan = buses.select_bus()
    assert plan.interface == "udp_multicast" and plan.needs_netns
    assert "errno 97" in plan.message
    monkeypatch.setattr(buses, "in_private_netns", lambda: True)
    plan = buses.select_bus()
    assert plan.interface == "udp_multicast" and not plan.needs_netns
    monkeypatch.setattr(buses, "in_private_netns", lambda: False)
    monkeypatch.setattr(buses, "netns_available", lambda: (False, "not root"))
    plan = buses.select_bus()
    assert plan.interface == "virtual" and plan.single_process and "not root" in plan.message
    assert buses.select_bus(allow_netns=False).interface == "virtual"
    # Without the fallback (hil control), the default is kept and the message says why it fails.
    plan = buses.select_bus(fallback=False)
    assert plan.describe() == "socketcan:vcan0" and "errno 97" in plan.message


def test_udp_multicast_is_refused_outside_a_private_namespace(clean_can_config, monkeypatch):
    monkeypatch.delenv("HIL_ALLOW_MULTICAST", raising=False)
    if buses.in_private_netns():
        pytest.skip("this test runs inside a private namespace already")
    plan = buses.select_bus("udp_multicast")
    assert plan.needs_netns
    with pytest.raises(buses.BusUnavailableError, match="private network namespace"):
        buses.open_bus(plan)
    plan.needs_netns = False  # even if a caller clears the flag, open_bus checks the namespace
    with pytest.raises(buses.BusUnavailableError, match="refusing udp_multicast"):
        buses.open_bus(plan)


def test_socketcan_open_error_explains(clean_can_config):
    if buses.af_can_available()[0]:
        pytest.skip("this kernel has SocketCAN")
    with pytest.raises(buses.BusUnavailableError) as info:
        buses.open_bus(buses.select_bus("socketcan", "vcan0"))
    text = str(info.value)
    assert "cannot open CAN interface 'socketcan' channel 'vcan0'" in text
    assert "errno 97" in text and "hil vcan up" in text and "udp_multicast" in text


def test_af_can_detection_matches_the_kernel():
    ok, reason = buses.af_can_available()
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        really = True
    except OSError as exc:
        really = False
        assert str(exc.errno) in reason
    assert ok == really


def test_receive_buffer_is_raised_on_a_real_socket():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        before = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        granted = buses.raise_receive_buffer(sock, 4 * before)
        if os.geteuid() == 0:   # SO_RCVBUFFORCE ignores rmem_max
            assert granted >= 4 * before
        else:
            assert granted >= before
    finally:
        sock.close()


def test_can_filters_for_ids():
    assert buses.can_filters_for([0x031, 0x030, 0x030]) == [
        {"can_id": 0x030, "can_mask": 0x7FF, "extended": False},
        {"can_id": 0x031, "can_mask": 0x7FF, "extended": False}]


# --- round trips -----------------------------------------------------------------------------


def test_frame_round_trip_over_the_virtual_bus_with_filters(clean_can_config):
    plan = buses.select_bus("virtual", "test-round-trip")
    bench = buses.open_bus(plan)
    controller = buses.open_bus(plan, can_filters=buses.can_filters_for(
        [CODECS.encoder_position.frame_id, CODECS.chamber_pressures.frame_id]))
    try:
        enc = CODECS.encoder_position
        msg = enc.new_message()
        sent = []
        for counter in range(20):
            position = -0.08 + counter * 0.00123457
            enc.pack_into(msg.data, position, 1, 0, counter)
            bench.send(msg)
            sent.append(position)
        bench.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
        pressures = CODECS.chamber_pressures.new_message()
        CODECS.chamber_pressures.pack_into(pressures.data, 1.5e6, 2.25e6, 1, 0)
        bench.send(pressures)
        guard = FrameGuard(enc)
        p_guard = FrameGuard(CODECS.chamber_pressures)
        disp = Dispatcher([guard, p_guard])
        received = []
        while True:
            rx = controller.recv(timeout=0.5)
            if rx is None:
                break
            g = disp.dispatch(rx)
            if g is guard:
                received.append(enc.unpack(guard.data)[0])
        assert received == pytest.approx(sent, abs=0.5e-7)
        assert guard.counts()["accepted"] == 20 and guard.rejected == 0
        assert disp.unknown_id == 0                      # 0x123 was filtered out before Python
        assert CODECS.chamber_pressures.unpack(p_guard.data)[:2] == (1.5e6, 2.25e6)
    finally:
        bench.shutdown()
        controller.shutdown()


def test_socketcan_round_trip_with_kernel_filters_and_receive_buffer(clean_can_config):
    """On a kernel with vcan0 (e.g. tools/vcan_vm.py): the default plan, kernel filters, buffer."""
    status = buses.vcan_status()
    if not status.usable:
        pytest.skip(f"vcan0 is not usable here: {status.short_reason()}")
    plan = buses.select_bus()
    assert plan.describe() == "socketcan:vcan0" and plan.source == "default"
    enc = CODECS.encoder_position
    with buses.open_bus(plan) as bench, \
            buses.open_bus(plan, can_filters=buses.can_filters_for([enc.frame_id]),
                           receive_buffer_bytes=1 << 20) as controller:
        granted = controller.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        assert granted >= 1 << 20
        msg = enc.new_message()
        for counter in range(5):
            bench.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
            enc.pack_into(msg.data, 0.001 * counter, 1, 0, counter)
            bench.send(msg)
        guard = FrameGuard(enc)
        disp = Dispatcher([guard])
        got = []
        while (rx := controller.recv(timeout=0.5)) is not None:
            if disp.dispatch(rx) is guard:
                got.append(enc.unpack(guard.data)[0])
            assert rx.timestamp > 1e9          # kernel receive timestamps on the time.time() clock
        assert got == pytest.approx([0.001 * c for c in range(5)], abs=0.5e-7)
        assert disp.unknown_id == 0            # 0x123 never reached Python: kernel filter


RECEIVER = textwrap.dedent(r"""
    import json, subprocess, sys, time
    from hil.can import buses
    from hil.can.frames import load_codecs
    from hil.can.guard import Dispatcher, FrameGuard
    assert buses.in_private_netns(), "not in a private namespace"
    codecs = load_codecs()
    plan = buses.select_bus("udp_multicast")
    assert not plan.needs_netns
    bus = buses.open_bus(plan, receive_buffer_bytes=1 << 21)
    import socket as _socket
    rcvbuf = buses.receive_socket(bus).getsockopt(_socket.SOL_SOCKET, _socket.SO_RCVBUF)
    guard = FrameGuard(codecs.encoder_position)
    valve = FrameGuard(codecs.valve_command)
    disp = Dispatcher([guard, valve])
    sender = subprocess.Popen([sys.executable, "-c", sys.argv[1]])
    positions = []
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        msg = bus.recv(timeout=0.5)
        if msg is None:
            if sender.poll() is not None:
                break
            continue
        g = disp.dispatch(msg)
        if g is guard:
            positions.append(codecs.encoder_position.unpack(guard.data)[0])
        if valve.accepted:
            break
    sender.wait(timeout=10)
    bus.shutdown()
    print(json.dumps({"positions": positions, "counts": disp.counts(),
                      "sender_rc": sender.returncode, "rcvbuf": rcvbuf}))
""")

SENDER = textwrap.dedent(r"""
    import time, can
    from hil.can import buses
    from hil.can.frames import load_codecs
    codecs = load_codecs()
    bus = buses.open_bus(buses.select_bus("udp_multicast"))
    time.sleep(0.3)   # the receiver joined the group before starting us; let our socket settle
    enc = codecs.encoder_position
    msg = enc.new_message()
    for counter in range(10):
        enc.pack_into(msg.data, 0.001 * counter, 1, 0, counter)
        bus.send(msg)
        time.sleep(0.002)
    bus.send(msg)                                      # repeated counter 9
    enc.pack_into(msg.data, 0.5, 1, 0, 10)
    msg.data[0] ^= 0xFF                                # corrupted
    bus.send(msg)
    enc.pack_into(msg.data, 0.02, 1, 0, 2)                # stale (counter far behind)
    bus.send(msg)
    bus.send(can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False))
    enc.pack_into(msg.data, 0.011, 1, 0, 11)              # skips 10: accepted, 1 lost
    bus.send(msg)
    valve = codecs.valve_command.new_message()
    codecs.valve_command.pack_into(valve.data, 0.0, 0, 11, 0)
    time.sleep(0.01)
    bus.send(valve)                                    # end marker
    time.sleep(0.05)
    bus.shutdown()
""")


@pytest.mark.netns
def test_udp_multicast_round_trip_between_two_processes_in_a_private_namespace():
    require_netns()
    env = dict(os.environ)
    env.pop(buses.NETNS_ENV, None)
    env.pop("HIL_ALLOW_MULTICAST", None)
    t0 = time.monotonic()
    result = subprocess.run(buses.netns_command([sys.executable, "-c", RECEIVER, SENDER]),
                            capture_output=True, text=True, timeout=60, env=env,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["sender_rc"] == 0
    assert report["rcvbuf"] >= 1 << 21          # root: SO_RCVBUFFORCE on the UDP socket
    expected = [0.001 * c for c in range(10)] + [0.011]
    assert report["positions"] == pytest.approx(expected, abs=0.5e-7)
    enc = report["counts"]["EncoderPosition"]
    assert enc["accepted"] == 11 and enc["repeated"] == 1 and enc["bad_crc"] == 1
    assert enc["stale"] == 1 and enc["lost"] == 1 and enc["skips"] == 1
    assert report["counts"]["unknown_id"] == 1
    assert report["counts"]["ValveCommand"]["accepted"] == 1
    assert time.monotonic() - t0 < 60


@pytest.mark.netns
def test_reexec_in_netns_restarts_the_program_inside_a_namespace():
    require_netns()
    script = ("import os, sys\nfrom hil.can import buses\n"
              "if os.environ.get(buses.NETNS_ENV) != '1':\n    buses.reexec_in_netns()\n"
              "print('inside', buses.in_private_netns(), sys.argv[1:])\n")
    result = subprocess.run([sys.executable, "-c", script, "arg1"], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "inside True ['arg1']"


@pytest.mark.netns
def test_enter_private_netns_moves_this_process_in_place():
    """No re-execution: the same process (pid), only lo visible, multicast looping back on it,
    children inside too; a socket opened before stays in the host's namespace."""
    require_netns()
    script = textwrap.dedent("""
        import json, os, socket, struct, subprocess, sys
        from hil.can import buses
        pid = os.getpid()
        host_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        cookie = lambda s: struct.unpack("Q", s.getsockopt(socket.SOL_SOCKET, 71, 8))[0]
        host_cookie = cookie(host_sock)   # SO_NETNS_COOKIE (Linux 5.14+): the socket's netns
        entered = buses.enter_private_netns()
        grp = "239.74.163.77"
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("", 43177))
        rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                      struct.pack("4sl", socket.inet_aton(grp), socket.INADDR_ANY))
        rx.settimeout(5)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.sendto(b"hello", (grp, 43177))
        child = subprocess.run([sys.executable, "-c",
                                "import socket; print([n for _, n in socket.if_nameindex()])"],
                               capture_output=True, text=True).stdout.strip()
        print(json.dumps({"entered": entered, "same_pid": os.getpid() == pid,
                          "host_sock_stays": cookie(host_sock) == host_cookie,
                          "new_sock_inside": cookie(rx) != host_cookie,
                          "names": [n for _, n in socket.if_nameindex()],
                          "inside": buses.in_private_netns(), "env": os.environ.get(buses.NETNS_ENV),
                          "got": rx.recv(16).decode(), "child": child}))
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=60, env={k: v for k, v in os.environ.items()
                                             if k != buses.NETNS_ENV})
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["entered"] is True and report["same_pid"] is True
    assert report["names"] == ["lo"] and report["inside"] is True and report["env"] == "1"
    assert report["got"] == "hello"
    assert report["child"] == "['lo']"
    assert report["host_sock_stays"] is True and report["new_sock_inside"] is True


@pytest.mark.netns
def test_enter_private_netns_declines_with_another_thread_running():
    """A namespace is a thread's: with a second Python thread it says False (re-exec instead)
    and this process stays where it was."""
    require_netns()
    script = textwrap.dedent("""
        import os, socket, threading
        from hil.can import buses
        stop = threading.Event()
        t = threading.Thread(target=stop.wait); t.start()
        names = socket.if_nameindex()
        print(buses.enter_private_netns(), socket.if_nameindex() == names,
              os.environ.get(buses.NETNS_ENV))
        stop.set(); t.join()
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=60, env={k: v for k, v in os.environ.items()
                                             if k != buses.NETNS_ENV})
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False True None"


def test_enter_private_netns_refuses_to_nest(monkeypatch):
    monkeypatch.setenv(buses.NETNS_ENV, "1")
    with pytest.raises(buses.BusUnavailableError, match="refusing to nest"):
        buses.enter_private_netns()


# --- hil vcan --------------------------------------------------------------------------------


def test_vcan_status_json_matches_detection():
    result = CliRunner().invoke(cli.cli, ["vcan", "status", "--json"])
    report = json.loads(result.output)
    status = buses.vcan_status()
    assert report["af_can"] == status.af_can and report["exists"] == status.exists
    assert result.exit_code == (0 if status.usable else 1)
    assert report["hil_run_would_use"] == buses.select_bus().describe()


def test_vcan_up_creates_an_interface_where_the_kernel_allows():
    """Runs on a kernel with vcan as root (tools/vcan_vm.py); creates and deletes a test link."""
    if not buses.af_can_available()[0] or os.geteuid() != 0:
        pytest.skip("needs a kernel with SocketCAN and root")
    name = "vcanhiltest"
    try:
        result = CliRunner().invoke(cli.cli, ["vcan", "up", "--channel", name, "--json"])
        assert result.exit_code == 0, result.output
        report = json.loads(result.output)
        assert report["usable"] and report["status"]["kind"] == "vcan"
        assert buses.vcan_status(name).usable
        again = CliRunner().invoke(cli.cli, ["vcan", "status", "--channel", name])
        assert again.exit_code == 0 and f"{name}: present, up" in again.output
    finally:
        subprocess.run(["ip", "link", "del", "dev", name], capture_output=True)


def test_vcan_up_explains_why_not_where_the_kernel_has_no_can():
    if buses.af_can_available()[0]:
        pytest.skip("this kernel has SocketCAN; `hil vcan up` would really create vcan0")
    result = CliRunner().invoke(cli.cli, ["vcan", "up"])
    assert result.exit_code == 1
    assert "vcan0 cannot be created here" in result.output
    assert "errno 97" in result.output or "not root" in result.output or "root" in result.output
    assert "Falling back to python-can's" in result.output


def test_reexec_refuses_to_nest(monkeypatch):
    monkeypatch.setenv(buses.NETNS_ENV, "1")
    with pytest.raises(buses.BusUnavailableError, match="refusing to nest"):
        buses.reexec_in_netns(["true"])


def test_netns_command_sets_up_loopback_multicast_only():
    cmd = buses.netns_command(["prog", "--flag"])
    assert cmd[:3] == ["unshare", "--net", "--"] and cmd[-2:] == ["prog", "--flag"]
    script = cmd[5]
    for step in buses.NETNS_SETUP:
        assert step in script
    assert "224.0.0.0/4 dev lo" in script and f"export {buses.NETNS_ENV}=1" in script

"""Run inside a private network namespace (tests/test_firmware_udp.py): firmware_ref's
``hilfw-controller -i udp_multicast`` on python-can's udp_multicast bus.

Usage: python firmware_udp_guest.py ROOT WORKDIR SECONDS

1. ``layout``: a raw socket in the group catches the program's first datagrams (its start-up
   heartbeats); each is checked against python-can's own ``pack_message`` of what it decodes.
   Then six datagrams that are not a classic data frame in that layout are sent to it (its
   summary must count them as undecodable).
2. ``firmware`` / ``python``: ``hil bench --clock lockstep`` for SECONDS of bench time, once with
   the C program as the controller and once with ``hil control --clock lockstep``; the bench's
   summaries and records are left in WORKDIR (``fw-bench.*``, ``py-bench.*``).
Prints one JSON line.
"""
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time

ROOT, WORK, SECONDS = sys.argv[1], sys.argv[2], float(sys.argv[3])
GROUP, PORT = "239.74.163.2", 43113
sys.path.insert(0, ROOT)
env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
EXE = os.path.join(ROOT, "firmware_ref", "build", "hilfw-controller")
PARAMS = os.path.join(WORK, "params.txt")
BUS = ["-i", "udp_multicast", "-c", GROUP]
out = {}


def firmware(*args):
    return subprocess.Popen([EXE, "--params", PARAMS, "-i", "udp_multicast", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop(proc, timeout=30):
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


subprocess.run([sys.executable, "-m", "hil", "firmware", "params", "--test", "1", "--out",
                PARAMS], cwd=ROOT, env=env, check=True, capture_output=True)

# 1. the datagrams' layout
from can.interfaces.udp_multicast.utils import pack_message, unpack_message  # noqa: E402

from hil.can.e2e import crc_ok  # noqa: E402
from hil.rt.datagram import decode  # noqa: E402

sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
sock.bind(("", PORT))
sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                struct.pack("=4sl", socket.inet_aton(GROUP), socket.INADDR_ANY))
sock.settimeout(5.0)
fw = firmware("--lockstep", "--arm-timeout", "5")   # no bench: heartbeats while it waits
datagrams = []
try:
    while len(datagrams) < 3:
        datagrams.append(sock.recv(4096))
except socket.timeout:
    pass
# What it must count and ignore: not python-can's layout of a classic data frame.
import can  # noqa: E402

good = pack_message(can.Message(arbitration_id=0x031, data=bytes(8), is_extended_id=False))
bad = [b"not msgpack", good[:-3], good + b"\x00",
       pack_message(can.Message(arbitration_id=0x031, is_remote_frame=True, dlc=8,
                                is_extended_id=False)),
       pack_message(can.Message(arbitration_id=0x031, data=bytes(12), is_fd=True,
                                is_extended_id=False)),
       pack_message(can.Message(arbitration_id=0x031, data=bytes(8), channel="x",
                                is_extended_id=False))]
for raw in bad:
    sock.sendto(raw, (GROUP, PORT))   # queued to every member when sendto returns
_, fw_err = stop(fw)                   # it counts what is still queued at its stop
sock.close()
out["malformed_sent"] = len(bad)
out["layout_stderr"] = fw_err[-1500:]
layout = []
for raw in datagrams:
    msg = unpack_message(raw, check=True)
    layout.append({"id": msg.arbitration_id, "dlc": msg.dlc, "extended": msg.is_extended_id,
                   "repacked_equal": pack_message(msg) == raw,
                   "fast_decoder": decode(raw, 0.0) is not None,
                   "crc_ok": crc_ok(msg.arbitration_id, msg.data)})
out["layout"] = layout


# 2. lockstep: the bench against the C program, then against the Python controller
def lockstep(tag, controller_argv):
    rec, summ = os.path.join(WORK, f"{tag}-bench.npy"), os.path.join(WORK, f"{tag}-bench.json")
    bench = subprocess.Popen([sys.executable, "-m", "hil", "bench", *BUS, "--clock", "lockstep",
                              "--duration", str(SECONDS), "--record", rec, "--summary", summ],
                             cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    ctrl = subprocess.Popen(controller_argv, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    try:
        _, bench_err = bench.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        bench.kill()
        _, bench_err = bench.communicate()
    wall = time.monotonic() - t0
    _, ctrl_err = stop(ctrl)
    return {"bench_rc": bench.returncode, "controller_rc": ctrl.returncode,
            "bench_stderr": bench_err[-1500:], "controller_stderr": ctrl_err[-1500:],
            "wall_s": round(wall, 2)}


def records(tag):
    """Both controllers write the same record files and summary (hil control's flags)."""
    return ["--signals", os.path.join(WORK, f"{tag}-control.npy"),
            "--jitter", os.path.join(WORK, f"{tag}-jitter.npy"),
            "--summary", os.path.join(WORK, f"{tag}-control.json")]


out["firmware"] = lockstep("fw", [EXE, "--params", PARAMS, "-i", "udp_multicast", "--lockstep",
                                  "--duration", str(SECONDS + 30), "--arm-timeout", "60",
                                  *records("fw")])
out["python"] = lockstep("py", [sys.executable, "-m", "hil", "control", *BUS, "--clock",
                                "lockstep", "--test", "1", "--duration", str(SECONDS + 30),
                                *records("py")])
print(json.dumps(out))

"""firmware_ref/linux: the SocketCAN controller program builds warning-free, reads the settings
hil.firmware writes, computes what the Python controller computes (offline --replay), rejects bad
settings naming file, line and key, and says clearly when the kernel has no CAN."""
from __future__ import annotations

import shutil
import socket
import subprocess

import numpy as np
import pytest

from bench_sim.params import load_bench_params
from hil.control.config import load_controller_config
from hil.control.controller import Controller
from hil.firmware import controller_binary, params_text, write_params
from hil.paths import FIRMWARE
from hil.mil.simulation import run_scenario

pytestmark = pytest.mark.skipif(shutil.which("make") is None or shutil.which("cc") is None,
                                reason="needs make and a C compiler")


@pytest.fixture(scope="module")
def binary():
    proc = subprocess.run(["make", "-C", str(FIRMWARE), "linux"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "warning" not in proc.stderr
    return controller_binary()


@pytest.mark.parametrize("scenario,diff", [("test2", "n2od"), ("custom", "2od")])
def test_replay_equals_python_controller(binary, tmp_path, scenario, diff):
    bench = load_bench_params()
    cfg = load_controller_config()
    result = run_scenario(bench, cfg, scenario, differentiator=diff, duration=3.0, seed=5)
    ctl = Controller.from_config(cfg, bench, cfg.scenario(scenario).trajectory, diff)
    params = write_params(tmp_path / "params.txt", ctl)
    rows = np.column_stack([result["t"], result["y_meas"], result["p1_meas"], result["p2_meas"]])
    csv = tmp_path / "inputs.csv"
    np.savetxt(csv, rows, delimiter=",", fmt="%.17g", header="t,y,p1,p2", comments="")
    proc = subprocess.run([str(binary), "--params", str(params), "--replay", str(csv)],
                          capture_output=True, text=True, check=True)
    got = np.loadtxt(proc.stdout.splitlines(), delimiter=",")
    # the same numbers as the closed loop's Python controller, to the last bit
    assert np.array_equal(got[:, 0], result["u"])
    assert np.array_equal(got[:, 1], result["v_est"])
    assert np.array_equal(got[:, 2], result["a_est"])
    assert not got[:, 3].any()


def test_bad_settings_name_file_line_and_key(binary, tmp_path):
    bench = load_bench_params()
    cfg = load_controller_config()
    text = params_text(Controller.from_config(cfg, bench))
    bad = tmp_path / "bad.txt"
    lines = text.splitlines()
    lines.insert(5, "law.c4 = 1.0")
    lines = [ln.replace("diff.k0 = 25.0", "diff.k0 = fast") for ln in lines]
    bad.write_text("\n".join(lines) + "\n")
    proc = subprocess.run([str(binary), "--params", str(bad), "--replay", "/dev/null"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert f"{bad}:6: law.c4: unknown key" in proc.stderr
    k0_line = next(i for i, ln in enumerate(lines, 1) if ln.startswith("diff.k0"))
    assert f"{bad}:{k0_line}: diff.k0: expected one number" in proc.stderr
    missing = tmp_path / "missing.txt"
    missing.write_text("\n".join(ln for ln in text.splitlines() if not ln.startswith("law.mass")))
    proc = subprocess.run([str(binary), "--params", str(missing), "--replay", "/dev/null"],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "law.mass: missing" in proc.stderr
    proc = subprocess.run([str(binary), "--fifo", "500", "--params", str(missing)],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "--fifo" in proc.stderr


def _af_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (OSError, AttributeError):
        return False


@pytest.mark.skipif(_af_can(), reason="this kernel has CAN: the error path does not apply")
def test_clear_error_without_kernel_can(binary, tmp_path):
    params = write_params(tmp_path / "p.txt", Controller.from_config(load_controller_config(),
                                                                     load_bench_params()))
    proc = subprocess.run([str(binary), "--params", str(params), "-i", "vcan0", "-d", "0.1"],
                          capture_output=True, text=True, timeout=10)
    assert proc.returncode == 1
    assert "this kernel has no CAN support" in proc.stderr


def test_hil_firmware_params_command_writes_what_the_program_reads(binary, tmp_path):
    from click.testing import CliRunner

    from hil.cli import cli

    out = tmp_path / "p.txt"
    runner = CliRunner()
    result = runner.invoke(cli, ["firmware", "params", "--test", "2", "--diff", "2od",
                                 "--recovery", "auto", "--out", str(out)])
    assert result.exit_code == 0, result.output
    text = out.read_text()
    assert "diff.kind = 2od" in text and "traj.amplitude = 0.05" in text
    assert "watchdog.recovery = auto" in text and "node.soft_limit_m = 0.078" in text
    csv = tmp_path / "in.csv"
    csv.write_text("t,y,p1,p2\n0,0,1e7,1e7\n0.001,1e-5,1e7,1e7\n")
    proc = subprocess.run([str(binary), "-p", str(out), "--replay", str(csv)],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and len(proc.stdout.splitlines()) == 2, proc.stderr
    bad = runner.invoke(cli, ["firmware", "params", "--test", "9"])
    assert bad.exit_code == 2 and "unknown scenario" in bad.output
    assert runner.invoke(cli, ["firmware", "--help"]).exit_code == 0


def test_udp_multicast_bus_argument_is_checked(binary, tmp_path):
    """A malformed udp_multicast bus is a bad argument (exit 2, naming it); outside a private
    network namespace the bus is refused (multicast must not leave the machine: exit 1)."""
    from hil.can.buses import in_private_netns

    params = write_params(tmp_path / "p.txt", Controller.from_config(load_controller_config(),
                                                                     load_bench_params()))
    for spec, why in (("udp_multicast:1.2.3.4", "1.2.3.4 is not an IPv4 multicast group"),
                      ("udp_multicast:239.1.1.1:70000", "port must be 1..65535"),
                      ("udp_multicastx", "expected udp_multicast[:GROUP[:PORT]]")):
        proc = subprocess.run([str(binary), "--params", str(params), "-i", spec, "--lockstep"],
                              capture_output=True, text=True, timeout=10)
        assert proc.returncode == 2, (spec, proc.stderr)
        assert f"-i {spec}: {why}" in proc.stderr
    if not in_private_netns():
        proc = subprocess.run([str(binary), "--params", str(params), "-i", "udp_multicast",
                               "--lockstep"], capture_output=True, text=True, timeout=10)
        assert proc.returncode == 1
        assert "udp_multicast refused: this network namespace has interfaces besides loopback" \
            in proc.stderr

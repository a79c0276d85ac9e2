"""Building the CANopen profile's two nodes for ``hil bench``, ``hil control`` and ``hil run``.

The controller side takes the clock, supervisor and options of a native
:class:`~hil.node.control_node.ControlNode` built from the run settings, so that both profiles
share one place where ``run.toml`` becomes node options.
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["PROFILES", "canopen_bench_node", "canopen_control_node", "heartbeat_ids"]

#: ``--profile`` choices
PROFILES = ("native", "canopen")


def canopen_bench_node(bus, params, clock_name: str, scenario=None, *, duration_s=None,
                       record_path: Path | None = None, summary_path: Path | None = None,
                       capacity: int | None = None, network_path: Path | None = None,
                       run_duration_s: float | None = None):
    """The bench as CANopen devices (:class:`bench_sim.canopen.bench.CanopenBenchNode`).

    Raises:
        UserInputError: a bad network file or EDS, or a fault the profile cannot apply.
    """
    from bench_sim.canopen.bench import CanopenBenchNode, CanopenBenchOptions
    from hil.canopen.config import load_network
    from hil.rt.clocks import make_clock

    net = load_network(network_path)
    clock = make_clock(clock_name, params.period,
                       **({"spin_s": 0.0} if clock_name == "realtime" else {}))
    return CanopenBenchNode(bus, net, params, clock, scenario, CanopenBenchOptions(
        duration_s=duration_s, record_path=record_path, summary_path=summary_path,
        capacity=capacity, run_duration_s=run_duration_s))


def canopen_control_node(native, rated_voltage_v: float, network_path: Path | None = None,
                         echo=None):
    """The controller as CANopen manager, with ``native``'s clock, supervisor and options.

    Args:
        native: a :class:`ControlNode` from the run settings (its bus is used; it is not run).
        rated_voltage_v: the voltage of a 100 % spool setpoint (the bench's rated voltage, V).
        network_path: the network file (default ``configs/canopen/network.toml``).
        echo: progress lines of the start-up.
    """
    from hil.canopen.config import load_network
    from hil.canopen.control_node import CanopenControlNode

    net = load_network(network_path)
    return CanopenControlNode(native.bus, net, native.controller, native.clock,
                              native.supervisor, native.options,
                              rated_voltage_v=rated_voltage_v, echo=echo)


def heartbeat_ids(network_path: Path | None = None) -> dict[int, str]:
    """Heartbeat COB-IDs of the profile -> "bench" (the devices) or "controller" (the manager)."""
    from hil.canopen.config import load_network

    net = load_network(network_path)
    ids = {0x700 + cfg.node_id: "bench" for cfg in net.nodes.values()}
    ids[0x700 + net.manager["node_id"]] = "controller"
    return ids


def check_canopen_inputs(network_path: Path | None, scenario) -> None:
    """Before a run starts: the network file, every EDS, and faults the profile can apply.

    Raises:
        UserInputError: naming the file, the key or the fault.
    """
    from bench_sim.canopen.bench import check_faults
    from hil.canopen.config import load_network
    from hil.canopen.protocol import load_eds

    net = load_network(network_path)
    for cfg in net.nodes.values():
        load_eds(cfg.eds, cfg.node_id)
    check_faults(scenario)


def received_ids(network_path: Path | None = None) -> list[int]:
    """COB-IDs the manager receives (for kernel filters): TPDO1, EMCY, heartbeat, SDO answers."""
    from hil.canopen.config import load_network

    net = load_network(network_path)
    return sorted(base + cfg.node_id for cfg in net.nodes.values()
                  for base in (0x180, 0x080, 0x700, 0x580))

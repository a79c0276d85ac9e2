"""CAN buses through python-can only: choosing the interface, opening it, and the fallback chain.

Nothing here is a home-made bus: every bus is ``can.Bus(interface=..., channel=..., **kwargs)``.

API::

    plan = select_bus()                      # what `hil run` uses: see the fallback chain below
    plan = select_bus("pcan", "PCAN_USBBUS1", bitrate=1_000_000)   # the user's choice, no fallback
    print(plan.message)                      # one paragraph: what is used and why
    if plan.needs_netns:                     # udp_multicast fallback, not yet inside a namespace
        move_into_private_netns()            # in place, else the program restarts inside one
        plan = select_bus()                  # inside it now
    bus = open_bus(plan, can_filters=can_filters_for([0x020, 0x701]), receive_buffer_bytes=1 << 20)

    vcan_status("vcan0")  -> VcanStatus      # AF_CAN usable? vcan0 present and up? why not?
    netns_available()     -> (bool, reason)  # can a private network namespace be created here?
    netns_command(argv)   -> list[str]       # argv wrapped to run in a fresh namespace (lo + multicast)
    in_private_netns()    -> bool            # only a loopback interface is visible
    parse_bus_kwargs(["receive_own_messages=True"]) -> {"receive_own_messages": True}
    bus_kwargs_texts({"fd": False})    -> ["fd=False"]  # read back the same (for a child's flags)

Choosing the interface (:func:`select_bus`):

1. ``interface``/``channel`` given (CLI flags): used as given; an unknown interface name raises
   :class:`~hil.errors.UserInputError` listing ``can.interfaces.VALID_INTERFACES``.
2. Otherwise python-can's own configuration, if it names an interface: ``can.rc``, the
   ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE`` environment variables, ``~/.canrc``,
   ``~/.can``, ``/etc/can.conf`` (via :func:`can.util.load_config`).
3. Otherwise the default ``socketcan`` on ``vcan0``, and, only in this case, the fallback chain:
   vcan0 usable -> ``socketcan``/``vcan0``; else, if a private network namespace can be created
   (root, ``unshare``, ``ip``) -> python-can ``udp_multicast`` on 239.74.163.2 inside it; else a
   single-process ``virtual`` bus. Each fallback says so in ``plan.message``: ``udp_multicast``
   and ``virtual`` are test aids, not a CAN bus (no arbitration, no bit timing, no error frames,
   no bus load).

udp_multicast delivers a node's own frames back to it; pass ``can_filters`` (from
:func:`can_filters_for`) with the IDs the node receives and python-can drops the echoes.

Safety: :func:`open_bus` refuses ``udp_multicast`` outside a private network namespace (multicast
would leave through the machine's network interfaces) unless ``HIL_ALLOW_MULTICAST=1`` is set.
"""
from __future__ import annotations

import configparser
import ctypes
import errno
import json
import os
import shutil
import re
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Iterable, Sequence

import can

from hil.errors import UserInputError

__all__ = [
    "BusPlan", "BusUnavailableError", "VcanStatus", "DEFAULT_INTERFACE", "DEFAULT_CHANNEL",
    "MULTICAST_GROUP", "VIRTUAL_CHANNEL", "TEST_AID_INTERFACES", "NETNS_ENV", "NETNS_SETUP",
    "select_bus", "open_bus", "can_filters_for", "raise_receive_buffer", "af_can_available",
    "link_info", "vcan_status", "netns_available", "netns_command", "in_private_netns",
    "reexec_in_netns", "enter_private_netns", "move_into_private_netns", "valid_interfaces",
    "is_physical", "receive_socket", "parse_bus_kwargs", "bus_kwargs_texts",
]

DEFAULT_INTERFACE = "socketcan"
DEFAULT_CHANNEL = "vcan0"
#: IPv4 group for the udp_multicast fallback (python-can's DEFAULT_GROUP_IPv4; administrative
#: scope). IPv4 because the namespace routes 224.0.0.0/4 to loopback.
MULTICAST_GROUP = "239.74.163.2"
VIRTUAL_CHANNEL = "hil"
TEST_AID_INTERFACES = frozenset({"virtual", "udp_multicast"})
#: Set to "1" in the environment of a program re-executed inside a private namespace.
NETNS_ENV = "HIL_NETNS"
#: Commands run as root inside a fresh network namespace so multicast stays on loopback.
NETNS_SETUP = ("ip link set lo up", "ip link set lo multicast on",
               "ip route add 224.0.0.0/4 dev lo")

# Channel and options used when an interface is chosen without them (classic CAN everywhere).
_DEFAULT_CHANNELS = {"socketcan": DEFAULT_CHANNEL, "virtual": VIRTUAL_CHANNEL,
                     "udp_multicast": MULTICAST_GROUP}
_DEFAULT_KWARGS = {"udp_multicast": {"fd": False, "hop_limit": 1}}

TEST_AID_NOTE = ("python-can's udp_multicast and virtual interfaces are test aids, not a CAN "
                 "bus: no arbitration, no bit timing, no error frames, no bus load; timing "
                 "measured over them says nothing about a real bus.")


class BusUnavailableError(UserInputError):
    """The chosen interface/channel cannot be opened (missing driver, device, or permission)."""


def valid_interfaces() -> list[str]:
    """python-can's interface names (``can.interfaces.VALID_INTERFACES``), sorted."""
    return sorted(can.interfaces.VALID_INTERFACES)


def is_physical(interface: str, channel: Any) -> bool:
    """True unless the bus is a software one (virtual, udp_multicast, socketcan on vcan*)."""
    if interface in TEST_AID_INTERFACES:
        return False
    if interface == "socketcan" and str(channel or "").startswith("vcan"):
        return False
    return True


@dataclass
class BusPlan:
    """Which python-can bus to open, and why.

    Attributes:
        interface: python-can interface name.
        channel: its channel (``None`` lets the interface choose).
        kwargs: further ``can.Bus`` keyword arguments (bitrate, fd, ...).
        source: ``"flags"``, ``"python-can config"``, ``"default"`` or ``"fallback"``.
        message: one paragraph for the user: what is used and, for a fallback, why and what it
            is not.
        needs_netns: the plan is ``udp_multicast`` and this process is not yet inside a private
            network namespace: call :func:`reexec_in_netns` (or start the nodes with
            :func:`netns_command`) before :func:`open_bus`.
        single_process: the plan is a ``virtual`` bus, which only connects buses of one process:
            both nodes must run in this process.
        test_aid: ``udp_multicast`` or ``virtual``.
        physical: a real CAN interface (the controller's safe defaults apply).
    """

    interface: str
    channel: Any
    kwargs: dict = field(default_factory=dict)
    source: str = "default"
    message: str = ""
    needs_netns: bool = False

    @property
    def single_process(self) -> bool:
        return self.interface == "virtual"

    @property
    def test_aid(self) -> bool:
        return self.interface in TEST_AID_INTERFACES

    @property
    def physical(self) -> bool:
        return is_physical(self.interface, self.channel)

    def describe(self) -> str:
        """Short form, e.g. ``socketcan:vcan0``."""
        return f"{self.interface}:{self.channel}"

    def as_dict(self) -> dict:
        """For ``--json`` output and the run folder's record."""
        return {"interface": self.interface, "channel": self.channel, "kwargs": dict(self.kwargs),
                "source": self.source, "message": self.message, "needs_netns": self.needs_netns,
                "single_process": self.single_process, "test_aid": self.test_aid,
                "physical": self.physical}


# ---------------------------------------------------------------------------------------------
# Detection
# ---------------------------------------------------------------------------------------------


def af_can_available() -> tuple[bool, str]:
    """Can this kernel open a raw CAN socket? Returns (ok, reason)."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return False, "this Python has no socket.AF_CAN (not Linux?)"
    try:
        sock = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        name = errno.errorcode.get(exc.errno, str(exc.errno))
        if exc.errno == errno.EAFNOSUPPORT:
            return False, (f"the kernel has no SocketCAN: socket(AF_CAN, SOCK_RAW, CAN_RAW) "
                           f"failed with errno {exc.errno} ({name}, {exc.strerror}); the modules "
                           f"can and can-raw are not loaded or not built")
        return False, f"socket(AF_CAN) failed with errno {exc.errno} ({name}, {exc.strerror})"
    sock.close()
    return True, "SocketCAN raw sockets work"


def link_info(name: str) -> dict | None:
    """``ip -json -details link show dev NAME`` as a dict, or None if there is no such link."""
    ip = shutil.which("ip")
    if ip is None:
        try:
            names = [n for _, n in socket.if_nameindex()]
        except OSError:
            return None
        return {"ifname": name, "flags": []} if name in names else None
    result = subprocess.run([ip, "-json", "-details", "link", "show", "dev", name],
                            capture_output=True, text=True, timeout=10)
    if result.returncode != 0:
        return None
    try:
        links = json.loads(result.stdout)
    except ValueError:
        return None
    return links[0] if links else None


@dataclass
class VcanStatus:
    """Whether a vcan interface can be used here, and why not.

    Attributes:
        channel: the interface name (``vcan0``).
        af_can: raw CAN sockets work in this kernel.
        af_can_reason: the detail (errno) when they do not.
        exists: the link exists in this network namespace.
        kind: its ``info_kind`` (``vcan``, ``can``, ...), if known.
        up: the link is administratively up.
    """

    channel: str
    af_can: bool
    af_can_reason: str
    exists: bool
    kind: str | None
    up: bool

    @property
    def usable(self) -> bool:
        return self.af_can and self.exists and self.up

    def short_reason(self) -> str:
        """One clause: why the channel cannot be used ("" if it can)."""
        if self.usable:
            return ""
        if not self.af_can:
            return "no SocketCAN in this kernel (socket(AF_CAN) fails: " + (
                self.af_can_reason.split("failed with ", 1)[-1].split(";")[0]) + ")"
        if not self.exists:
            return f"{self.channel} does not exist"
        return f"{self.channel} is down"

    def explain(self) -> str:
        """What is wrong and how to fix it (or that all is well)."""
        if self.usable:
            return f"{self.channel} is up ({self.kind or 'CAN'}) and SocketCAN works."
        cmds = (f"sudo modprobe vcan && sudo ip link add dev {self.channel} type vcan "
                f"&& sudo ip link set up {self.channel}")
        if not self.af_can:
            return (f"{self.channel} cannot be used: {self.af_can_reason}. On a kernel with CAN "
                    f"support run `hil vcan up` (or `{cmds}`); where the kernel has no CAN "
                    f"modules at all, tools/vcan_vm.py boots one that has, under QEMU.")
        if not self.exists:
            return f"{self.channel} does not exist: run `hil vcan up` (or `{cmds}`)."
        return (f"{self.channel} exists but is down: run `hil vcan up` "
                f"(or `sudo ip link set up {self.channel}`).")

    def as_dict(self) -> dict:
        return {"channel": self.channel, "af_can": self.af_can, "af_can_reason": self.af_can_reason,
                "exists": self.exists, "kind": self.kind, "up": self.up, "usable": self.usable,
                "explanation": self.explain()}


def vcan_status(channel: str = DEFAULT_CHANNEL) -> VcanStatus:
    """Inspect SocketCAN and the vcan link ``channel`` in this network namespace."""
    af_can, reason = af_can_available()
    info = link_info(channel)
    kind = None
    up = False
    if info is not None:
        kind = (info.get("linkinfo") or {}).get("info_kind")
        up = "UP" in info.get("flags", [])
    return VcanStatus(channel, af_can, reason, info is not None, kind, up)


def in_private_netns() -> bool:
    """True if the only network interface visible is loopback (a namespace made for the tests)."""
    try:
        names = [n for _, n in socket.if_nameindex()]
    except OSError:
        return False
    return names == ["lo"]


@lru_cache(maxsize=1)
def netns_available() -> tuple[bool, str]:
    """Can a private network namespace with multicast on loopback be created here? (ok, reason).

    Tries it once (``unshare --net`` running the :data:`NETNS_SETUP` commands); cached.
    """
    if not sys.platform.startswith("linux"):
        return False, "network namespaces are a Linux feature"
    if os.geteuid() != 0:
        return False, "creating a network namespace needs root (this process is not root)"
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return False, f"the `{tool}` program is missing (util-linux / iproute2)"
    try:
        result = subprocess.run(netns_command(["true"]), capture_output=True, text=True,
                                timeout=20)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"`unshare --net` failed: {exc}"
    if result.returncode != 0:
        return False, f"`unshare --net` failed: {result.stderr.strip() or result.returncode}"
    return True, "a private network namespace (loopback only, multicast routed to lo) works"


def netns_command(argv: Sequence[str]) -> list[str]:
    """``argv`` wrapped to run in a fresh network namespace with multicast on loopback only.

    The namespace has only ``lo``, brought up with multicast on and 224.0.0.0/4 routed to it, so
    udp_multicast frames never leave the namespace. It ends when its last process exits. The
    wrapped program finds ``HIL_NETNS=1`` in its environment. Needs root.
    """
    setup = " && ".join(NETNS_SETUP)
    return ["unshare", "--net", "--", "sh", "-c",
            f'{setup} && export {NETNS_ENV}=1 && exec "$@"', "hil-netns", *argv]


_CLONE_NEWNET = 0x40000000


def _check_netns_entry() -> None:
    """Raise :class:`BusUnavailableError` unless a private namespace can be entered from here:
    not inside one already (no nesting), and namespaces available."""
    if os.environ.get(NETNS_ENV) == "1":
        raise BusUnavailableError("already inside a private network namespace "
                                  f"({NETNS_ENV}=1); refusing to nest another")
    ok, reason = netns_available()
    if not ok:
        raise BusUnavailableError(f"cannot create a private network namespace: {reason}")


def move_into_private_netns(before_reexec=None) -> None:
    """Into a fresh private network namespace: in place (:func:`enter_private_netns`), else by
    re-executing this program there (:func:`reexec_in_netns`, which never returns), after
    calling ``before_reexec()`` (e.g. handing a socket over through the exec).

    Raises:
        BusUnavailableError: as :func:`enter_private_netns`.
    """
    if enter_private_netns():
        return
    if before_reexec is not None:
        before_reexec()
    reexec_in_netns()


def enter_private_netns() -> bool:
    """Move this process into a fresh private network namespace in place (no re-execution).

    The same namespace :func:`netns_command` makes (only ``lo``, multicast on, 224.0.0.0/4 routed
    to it): ``unshare(CLONE_NEWNET)`` on this thread, then the :data:`NETNS_SETUP` commands as
    child processes (they inherit it), and ``HIL_NETNS=1`` in the environment for the children
    to come. Sockets opened before stay in the host's namespace (``hil run --live`` relies on
    that). It saves the re-executed program's second start (its imports: about 0.8 s of a
    ``hil run``'s start-up here).

    Returns:
        True once inside; False if it cannot be done in place (another Python thread runs: the
        namespace would be this thread's only), so :func:`reexec_in_netns` has to.

    Raises:
        BusUnavailableError: already inside one, namespaces are unavailable, or the setup failed
            (this process is then back in its own namespace).
    """
    _check_netns_entry()
    import threading

    from hil.rt.libc import libc

    lib = libc(use_errno=True)
    if threading.active_count() > 1 or lib is None or not hasattr(lib, "setns"):
        return False
    home = os.open("/proc/self/ns/net", os.O_RDONLY)
    try:
        if lib.unshare(_CLONE_NEWNET) != 0:
            raise BusUnavailableError("cannot create a private network namespace: unshare("
                                      f"CLONE_NEWNET): {os.strerror(ctypes.get_errno())}")
        for command in NETNS_SETUP:
            done = subprocess.run(command.split(), capture_output=True, text=True, timeout=20)
            if done.returncode != 0:
                lib.setns(home, _CLONE_NEWNET)
                raise BusUnavailableError(f"setting up the private network namespace: "
                                          f"`{command}` failed: {done.stderr.strip()}")
    finally:
        os.close(home)
    os.environ[NETNS_ENV] = "1"
    return True


def reexec_in_netns(argv: Sequence[str] | None = None) -> None:
    """Replace this process by itself (or ``argv``) running inside a fresh private namespace.

    What ``hil run`` and the others do for the udp_multicast fallback when
    :func:`enter_private_netns` cannot (another thread runs); both nodes then start as children of
    the re-executed launcher and share its namespace. Never returns.

    Raises:
        BusUnavailableError: already inside one (refuses to loop), or namespaces are unavailable.
    """
    _check_netns_entry()
    if argv is None:
        argv = [sys.executable, *_original_argv()]
    sys.stdout.flush()
    sys.stderr.flush()
    cmd = netns_command(argv)
    os.execvp(cmd[0], cmd)


def _original_argv() -> list[str]:
    """This program's arguments as started (``-m module`` kept: ``sys.orig_argv`` in 3.10+)."""
    orig = list(getattr(sys, "orig_argv", []) or [])
    if orig:
        return orig[1:]  # drop the interpreter; sys.executable replaces it
    return list(sys.argv)


# ---------------------------------------------------------------------------------------------
# Choosing and opening
# ---------------------------------------------------------------------------------------------


def _check_interface(interface: str, where: str) -> None:
    if interface not in can.interfaces.VALID_INTERFACES:
        raise UserInputError(f"{where}: unknown CAN interface {interface!r}; python-can knows: "
                             + ", ".join(valid_interfaces()))


def _configured_interface() -> str | None:
    """The interface named by python-can's own configuration sources, if any."""
    sources = (lambda: can.rc, can.util.load_environment_config, can.util.load_file_config)
    for source in sources:
        cfg = source() or {}
        name = cfg.get("interface") or cfg.get("bustype")
        if name:
            return str(name)
    return None


def _python_can_config(interface: str | None, channel: Any) -> dict:
    """python-can's merged configuration for the given flags (empty if it names no interface)."""
    given = {}
    if interface is not None:
        given["interface"] = interface
    if channel is not None:
        given["channel"] = channel
    try:
        if interface is None and _configured_interface() is None:
            return given
        return dict(can.util.load_config(config=given))
    except can.CanInterfaceNotImplementedError as exc:
        raise UserInputError(f"python-can configuration (~/.canrc, CAN_INTERFACE): {exc}; "
                             "python-can knows: " + ", ".join(valid_interfaces())) from None
    except (ValueError, OSError, KeyError, configparser.Error) as exc:
        raise UserInputError(f"python-can configuration (~/.canrc, CAN_INTERFACE, CAN_CHANNEL) "
                             f"cannot be read: {exc}") from None


def _configured_plan(interface: str, cfg: dict, kwargs: dict, origin: str, how: str) -> BusPlan:
    """The plan for an interface named by flags or python-can's configuration.

    ``cfg`` is python-can's merged configuration without its ``interface`` key; a missing channel
    becomes the interface's default, the interface's default arguments fill what ``cfg`` leaves
    out, and ``kwargs`` (the caller's) override both.
    """
    channel = cfg.pop("channel", None)
    if channel is None:
        channel = _DEFAULT_CHANNELS.get(interface)
    for key, value in _DEFAULT_KWARGS.get(interface, {}).items():
        cfg.setdefault(key, value)
    cfg.update(kwargs)
    plan = BusPlan(interface, channel, cfg, origin)
    plan.message = _plan_message(plan, how)
    return _netns_flag(plan)


def select_bus(interface: str | None = None, channel: Any = None, *, fallback: bool = True,
               allow_netns: bool = True, **kwargs: Any) -> BusPlan:
    """Decide which bus to open (see the module docstring for the order).

    Args:
        interface: python-can interface name from a flag, or None.
        channel: channel from a flag, or None.
        fallback: allow the fallback chain when nothing was chosen (``hil run``); without it the
            default socketcan/vcan0 is returned even if it is unusable (``hil control``).
        allow_netns: allow the udp_multicast-in-a-namespace step of the chain.
        **kwargs: further ``can.Bus`` arguments (bitrate, fd, ...), passed through.

    Raises:
        UserInputError: an unknown interface name (listing python-can's), or an unreadable
            python-can configuration.
    """
    if interface is not None:
        _check_interface(interface, "--interface")
    if interface is not None or channel is not None:
        cfg = _python_can_config(interface, channel)
        chosen_interface = cfg.pop("interface", None) or DEFAULT_INTERFACE
        return _configured_plan(chosen_interface, cfg, kwargs, "flags", "as given")
    cfg = _python_can_config(None, None)
    if cfg.get("interface"):
        chosen_interface = cfg.pop("interface")
        _check_interface(chosen_interface, "python-can configuration (~/.canrc, CAN_INTERFACE)")
        return _configured_plan(chosen_interface, cfg, kwargs, "python-can config",
                                "from python-can's configuration "
                                "(can.rc, CAN_INTERFACE/CAN_CHANNEL, ~/.canrc)")
    cfg.pop("interface", None)
    cfg.pop("channel", None)
    cfg.update(kwargs)
    status = vcan_status(DEFAULT_CHANNEL)
    if status.usable or not fallback:
        plan = BusPlan(DEFAULT_INTERFACE, DEFAULT_CHANNEL, cfg, "default")
        plan.message = _plan_message(plan, "the default")
        if not status.usable:
            plan.message += " " + status.explain()
        return plan
    why = (f"{DEFAULT_CHANNEL} is not usable: {status.short_reason()} (`hil vcan status` says "
           f"how to get it).")
    if allow_netns:
        if in_private_netns() or os.environ.get(NETNS_ENV) == "1":
            plan = BusPlan("udp_multicast", MULTICAST_GROUP,
                           dict(_DEFAULT_KWARGS["udp_multicast"], **cfg), "fallback")
            plan.message = (f"CAN bus: {why} Falling back to python-can's udp_multicast on "
                            f"{MULTICAST_GROUP} inside this private network namespace. "
                            + TEST_AID_NOTE)
            return plan
        ok, reason = netns_available()
        if ok:
            plan = BusPlan("udp_multicast", MULTICAST_GROUP,
                           dict(_DEFAULT_KWARGS["udp_multicast"], **cfg), "fallback",
                           needs_netns=True)
            plan.message = (f"CAN bus: {why} Falling back to python-can's udp_multicast on "
                            f"{MULTICAST_GROUP} inside a private network namespace created for "
                            f"this run (loopback only: nothing leaves the machine). "
                            + TEST_AID_NOTE)
            return plan
        why += f" No private network namespace either: {reason}."
    plan = BusPlan("virtual", VIRTUAL_CHANNEL, cfg, "fallback")
    plan.message = (f"CAN bus: {why} Falling back to python-can's virtual bus: both nodes run "
                    f"in this one process. " + TEST_AID_NOTE)
    return plan


def _netns_flag(plan: BusPlan) -> BusPlan:
    if plan.interface == "udp_multicast":
        plan.needs_netns = not in_private_netns() and os.environ.get(NETNS_ENV) != "1"
    return plan


def _plan_message(plan: BusPlan, how: str) -> str:
    text = f"CAN bus: python-can {plan.interface!r} on channel {plan.channel!r} ({how})."
    if plan.test_aid:
        text += " " + TEST_AID_NOTE
    elif plan.physical:
        text += " This is a physical interface."
    return text


def can_filters_for(ids: Iterable[int]) -> list[dict]:
    """python-can ``can_filters`` that pass exactly these 11-bit IDs (kernel filters on socketcan).

    Frames of other IDs never reach Python on socketcan (python-can #474); other interfaces
    apply the same filters in software.
    """
    return [{"can_id": int(i), "can_mask": 0x7FF, "extended": False} for i in sorted(set(ids))]


def raise_receive_buffer(sock: socket.socket, nbytes: int) -> int:
    """Ask for a ``nbytes`` receive buffer on ``sock``; return what the kernel granted (bytes).

    As root ``SO_RCVBUFFORCE`` goes beyond ``net.core.rmem_max`` (python-can #657). The kernel
    doubles the value for bookkeeping; the return value is what ``getsockopt`` reports.
    """
    force = getattr(socket, "SO_RCVBUFFORCE", 33)
    try:
        sock.setsockopt(socket.SOL_SOCKET, force, nbytes)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def open_bus(plan: BusPlan, *, can_filters: list[dict] | None = None,
             receive_buffer_bytes: int | None = None, **kwargs: Any) -> can.BusABC:
    """Open the planned bus with ``can.Bus``.

    Args:
        plan: from :func:`select_bus`.
        can_filters: python-can filters, e.g. from :func:`can_filters_for`.
        receive_buffer_bytes: raise the receive socket's buffer to this (bytes): socketcan and
            udp_multicast; ignored by interfaces without an OS socket.
        **kwargs: extra ``can.Bus`` arguments (override the plan's).

    Raises:
        BusUnavailableError: the interface or channel cannot be opened (the message says which
            and how to fix it), or udp_multicast outside a private network namespace.
    """
    if plan.needs_netns:
        raise BusUnavailableError(f"{plan.describe()}: udp_multicast must run inside a private "
                                  "network namespace: `hil run` creates one for its nodes, "
                                  "`hil run --bus-only` keeps one for nodes started by hand "
                                  "(`hil attach RUN -- hil bench ...`)")
    if (plan.interface == "udp_multicast" and not in_private_netns()
            and os.environ.get("HIL_ALLOW_MULTICAST") != "1"):
        raise BusUnavailableError(
            f"{plan.describe()}: refusing udp_multicast outside a private network namespace "
            "(multicast would leave through this machine's network interfaces); run inside "
            "one (hil run does this by itself) or set HIL_ALLOW_MULTICAST=1 on a network where "
            "that is allowed")
    options = dict(plan.kwargs)
    options.update(kwargs)
    if can_filters is not None:
        options["can_filters"] = can_filters
    try:
        bus = can.Bus(interface=plan.interface, channel=plan.channel, **options)
    except Exception as exc:  # drivers raise CanError, OSError, ImportError, ValueError ...
        raise BusUnavailableError(_open_error(plan, exc)) from exc
    if receive_buffer_bytes:
        sock = receive_socket(bus)
        if sock is not None:
            try:
                raise_receive_buffer(sock, receive_buffer_bytes)
            except OSError:
                pass  # keep the kernel's default; the bus works, only with a smaller buffer
    return bus


def receive_socket(bus: can.BusABC) -> socket.socket | None:
    """The OS socket a bus receives on, where there is one (socketcan, udp_multicast), or None.

    udp_multicast keeps its socket in python-can's private ``_multicast._socket``: reached with
    ``getattr`` so a python-can change degrades to "no buffer change", not an error.
    """
    if isinstance(getattr(bus, "socket", None), socket.socket):
        return bus.socket
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    return sock if isinstance(sock, socket.socket) else None


def _open_error(plan: BusPlan, exc: Exception) -> str:
    text = (f"cannot open CAN interface {plan.interface!r} channel {plan.channel!r}: "
            f"{type(exc).__name__}: {exc}")
    if plan.interface == "socketcan":
        status = vcan_status(str(plan.channel))
        text += ". " + status.explain()
        if not status.af_can:
            text += (" Without flags, `hil run` falls back by itself to udp_multicast in a "
                     "private network namespace, or to a virtual bus.")
    elif isinstance(exc, ImportError) or "not installed" in str(exc).lower():
        extra = _EXTRAS.get(plan.interface)
        text += ". The interface's driver or Python package is missing" + (
            f": pip install 'python-can[{extra}]'" if extra else "") + "."
    return text


#: python-can's optional extras by interface (its pyproject's optional-dependencies).
_EXTRAS = {"slcan": "serial", "serial": "serial", "robotell": "serial", "seeedstudio": "seeedstudio",
           "pcan": "pcan", "gs_usb": "gs-usb", "canalystii": "canalystii", "cantact": "cantact",
           "nixnet": "nixnet", "neovi": "neovi", "sontheim": "sontheim", "remote": "remote",
           "canine": "canine", "zlgcan": "zlgcan", "candle": "candle", "vector": "cvector",
           "udp_multicast": "multicast"}


# ---------------------------------------------------------------------------------------------
# Extra can.Bus arguments from the command line (python-can's ``--bus-kwargs``)
# ---------------------------------------------------------------------------------------------

_BUS_KWARG = re.compile(r"^(?P<name>[_a-zA-Z][_a-zA-Z0-9]*)=(?P<value>\S+)$")
#: Keys with their own flag (--interface, --channel, --bitrate), refused in --bus-kwargs.
_OWN_FLAGS = {"interface": "--interface", "channel": "--channel", "bitrate": "--bitrate"}


def parse_bus_kwargs(items: Iterable[str], flag: str | None = "--bus-kwargs") -> dict[str, Any]:
    """``KEY=VALUE`` texts to ``can.Bus`` keyword arguments, as python-can's own CLI casts them.

    Values become int, float or bool where they read as one (``can.util.cast_from_string``:
    ``500000``, ``0.5``, ``true``), else stay strings. One text may hold several pairs separated
    by spaces (``"app_name=X serial=1234"``).

    Args:
        items: the texts, one per occurrence of the flag.
        flag: the flag's name, for the messages (None: they start with the text at fault).

    Raises:
        UserInputError: naming the flag and the text that is not ``KEY=VALUE``, or a key that
            has its own flag.
    """
    from can.util import cast_from_string

    def where(text: str) -> str:
        return f"{flag} {text!r}" if flag else repr(text)

    out: dict[str, Any] = {}
    for item in items:
        pairs = item.split()
        if not pairs:
            raise UserInputError(f"{where(item)}: expected KEY=VALUE, e.g. "
                                 "receive_own_messages=True")
        for pair in pairs:
            m = _BUS_KWARG.match(pair)
            if m is None:
                raise UserInputError(f"{where(pair)}: expected KEY=VALUE (KEY a Python name, "
                                     "VALUE without spaces), e.g. receive_own_messages=True")
            name = m["name"]
            if name in _OWN_FLAGS:
                raise UserInputError(f"{where(pair)}: {name} has its own flag, "
                                     f"use {_OWN_FLAGS[name]}")
            out[name] = cast_from_string(m["value"])
    return out


def _kwarg_text(value: Any) -> str:
    """The text :func:`parse_bus_kwargs` reads back as ``value`` (int, float, bool or str)."""
    if isinstance(value, float):
        import numpy as np

        return np.format_float_positional(value, unique=True, trim="0")
    return str(value)


def bus_kwargs_texts(kwargs: dict[str, Any]) -> list[str]:
    """``KEY=VALUE`` texts that :func:`parse_bus_kwargs` reads back as ``kwargs``.

    Args:
        kwargs: extra ``can.Bus`` arguments (int, float, bool or str values without spaces), as
            :func:`parse_bus_kwargs` returns them.
    """
    return [f"{key}={_kwarg_text(value)}" for key, value in kwargs.items()]

"""Opening a CAN bus by python-can's conventions.

Resolution order for every setting: explicit arguments, then the given ``config`` mapping (e.g.
the ``[bus]`` table of the project's TOML), then python-can's :func:`can.util.load_config`
(``can.rc``, the environment CAN_INTERFACE / CAN_CHANNEL / CAN_BITRATE / CAN_CONFIG, then
``/etc/can.conf``, ``~/.can``, ``~/.canrc``). Typical choices: ``socketcan`` / ``can0`` on the
vehicle, ``slcan`` for a USB adapter, ``virtual`` in one process, and python-can-remote across
processes (``python -m can_remote -i virtual`` serves; ``interface="remote",
channel="ws://127.0.0.1:PORT/"`` connects).
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
from collections.abc import Mapping
from typing import Any

import can
import can.util

__all__ = ["BusOpenError", "BusParams", "resolve_bus_config", "open_bus", "add_bus_arguments",
           "open_bus_from_args"]


@dataclasses.dataclass(frozen=True)
class BusParams:
    """The ``[bus]`` section: python-can settings; None leaves it to can.conf / CAN_* variables.

    Pass it as ``open_bus(config=params)`` (None fields are skipped, explicit arguments win).
    """

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None

    def __post_init__(self) -> None:
        if self.bitrate is not None and (isinstance(self.bitrate, bool)
                                         or not isinstance(self.bitrate, int) or self.bitrate <= 0):
            raise ValueError(f"bus.bitrate must be a positive integer (bit/s), got {self.bitrate!r}")


class BusOpenError(RuntimeError):
    """The bus could not be opened; names the interface and channel."""

    def __init__(self, interface: Any, channel: Any, problem: str):
        self.interface = interface
        self.channel = channel
        super().__init__(f"cannot open CAN bus interface={interface!r} channel={channel!r}: "
                         f"{problem}")


def _config_items(config: Mapping[str, Any] | Any | None) -> dict[str, Any]:
    if config is None:
        return {}
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    return {key: value for key, value in dict(config).items() if value is not None}


def resolve_bus_config(interface: str | None = None, channel: Any = None,
                       bitrate: int | None = None, *,
                       config: Mapping[str, Any] | Any | None = None,
                       context: str | None = None, **kwargs: Any) -> dict[str, Any]:
    """The keyword arguments ``can.Bus`` gets (see the module docstring for the order).

    Raises BusOpenError when no interface is configured anywhere or the name is unknown.
    """
    given = _config_items(config)
    explicit = {"interface": interface, "channel": channel, "bitrate": bitrate, **kwargs}
    given.update({key: value for key, value in explicit.items() if value is not None})
    try:
        resolved = dict(can.util.load_config(config=given, context=context))
    except can.CanInterfaceNotImplementedError as exc:
        name = given.get("interface")
        problem = (f"unknown interface (known: {', '.join(sorted(can.VALID_INTERFACES))})"
                   if name else "no interface given: pass interface=, set CAN_INTERFACE or "
                                "write can.conf")
        raise BusOpenError(name, given.get("channel"), problem) from exc
    except (ValueError, TypeError) as exc:
        raise BusOpenError(given.get("interface"), given.get("channel"), str(exc)) from exc
    return resolved


def _hint(exc: BaseException, interface: Any) -> str:
    """Short explanation of a backend failure."""
    cause: BaseException | None = exc
    while cause is not None:
        if isinstance(cause, OSError) and cause.errno == errno.EAFNOSUPPORT:
            return (f"{exc} (the kernel has no SocketCAN / PF_CAN; use interface='virtual' "
                    "in one process or a python-can-remote bus server across processes)")
        if isinstance(cause, ImportError):
            return f"{exc} (the backend {interface!r} needs a package that is not installed)"
        cause = cause.__cause__ or cause.__context__
    return f"{type(exc).__name__}: {exc}"


def open_bus(interface: str | None = None, channel: Any = None, bitrate: int | None = None, *,
             config: Mapping[str, Any] | Any | None = None, context: str | None = None,
             **kwargs: Any) -> can.BusABC:
    """Open a python-can bus; any failure raises BusOpenError naming interface and channel.

    ``bitrate`` in bit/s; extra ``kwargs`` go to the backend (e.g. ``receive_own_messages``).
    The caller owns the bus: close it with ``bus.shutdown()`` or use it as a context manager.
    """
    resolved = resolve_bus_config(interface, channel, bitrate, config=config, context=context,
                                  **kwargs)
    try:
        return can.Bus(**resolved)
    except Exception as exc:  # backends raise anything from OSError to ImportError
        raise BusOpenError(resolved.get("interface"), resolved.get("channel"),
                           _hint(exc, resolved.get("interface"))) from exc


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """``-i/--interface``, ``-c/--channel``, ``-b/--bitrate`` as python-can's scripts have them
    (unset options default to None, so configuration files and the environment apply)."""
    group = parser.add_argument_group("bus arguments")
    group.add_argument("-i", "--interface", default=None, choices=sorted(can.VALID_INTERFACES),
                       help="python-can interface (default: can.conf / CAN_INTERFACE)")
    group.add_argument("-c", "--channel", default=None,
                       help='channel, e.g. "can0" (socketcan), "/dev/ttyACM0" (slcan), '
                            '"ws://127.0.0.1:54701/" (remote)')
    group.add_argument("-b", "--bitrate", type=int, default=None, metavar="BITRATE",
                       help="bit rate in bit/s, e.g. 500000")


def open_bus_from_args(args: argparse.Namespace, *, config: Mapping[str, Any] | Any | None = None,
                       **kwargs: Any) -> can.BusABC:
    """:func:`open_bus` with the options that :func:`add_bus_arguments` added."""
    return open_bus(getattr(args, "interface", None), getattr(args, "channel", None),
                    getattr(args, "bitrate", None), config=config, **kwargs)

"""Opening a CAN bus by python-can's conventions.

Resolution order for every setting: explicit arguments (on the command line: the options of
python-can's own tools, :func:`add_bus_arguments`), then the given ``config`` mapping (e.g.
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
           "open_bus_from_args", "bus_options_from_args", "BUS_OPTION_KEYS"]


@dataclasses.dataclass(frozen=True)
class BusParams:
    """The ``[bus]`` section: python-can settings; None leaves it to can.conf / CAN_* variables.

    Pass it as ``open_bus(config=params)`` (None fields are skipped, explicit arguments win).
    """

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None

    def __post_init__(self) -> None:
        if self.interface is not None and self.interface not in can.VALID_INTERFACES:
            raise ValueError(f"bus.interface {self.interface!r} is not a python-can interface; "
                             f"one of: {', '.join(sorted(can.VALID_INTERFACES))}")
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


BUS_OPTION_KEYS = ("interface", "channel", "bitrate", "fd", "data_bitrate", "can_filters", "timing")
"""The settings :func:`can.cli.add_bus_arguments` can set (``--bus-kwargs`` adds any others)."""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of bit/s, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number of bit/s, got {value}")
    return value


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The bus options of python-can's own tools (:func:`can.cli.add_bus_arguments`):
    ``-i/-c/-b``, ``--fd``, ``--data-bitrate``, ``--timing``, ``--filter``, ``--bus-kwargs``.

    An option not given is absent from the namespace, so the configuration's ``[bus]`` and then
    can.conf / CAN_* apply (:func:`open_bus_from_args`). Adjusted here: ``-i`` shows its choices
    once (in the help text, not in both option spellings), bit rates must be positive.
    """
    import can.cli

    can.cli.add_bus_arguments(parser, filter_arg=True)
    options = parser._option_string_actions  # noqa: SLF001 - argparse has no public lookup
    interface = options["--interface"]
    interface.metavar = "INTERFACE"
    interface.help = ("python-can interface, one of: " + ", ".join(interface.choices)
                      + " (default: the configuration's [bus], then can.conf / CAN_INTERFACE)")
    options["--channel"].help = ('channel, e.g. "can0" (socketcan), "/dev/ttyACM0@1000000" '
                                 '(slcan), "ws://127.0.0.1:54701/" (remote)')
    for flag in ("--bitrate", "--data-bitrate"):
        options[flag].type = _positive_int
    options["--bitrate"].help = "bit rate in bit/s, e.g. 1000000 (default: [bus], then can.conf)"
    options["--filter"].metavar = "ID:MASK"
    options["--filter"].help = ("receive filters, hex: ID:MASK passes ids with id & MASK == ID & "
                                "MASK, ID~MASK the others (e.g. --filter 180:780 701:7FF)")


def bus_options_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The bus settings given on the command line (only those given), ``--bus-kwargs`` merged."""
    given = {key: getattr(args, key) for key in BUS_OPTION_KEYS if key in args}
    given.update(getattr(args, "bus_kwargs", None) or {})
    return given


def open_bus_from_args(args: argparse.Namespace, *, config: Mapping[str, Any] | Any | None = None,
                       **kwargs: Any) -> can.BusABC:
    """Open the bus from :func:`add_bus_arguments`' options; order: the command line, then
    ``config`` (the ``[bus]`` section), then python-can's can.conf / CAN_* (:func:`open_bus`).

    The merged settings go through :func:`can.cli.create_bus_from_namespace`, as in python-can's
    own tools; any failure is a :class:`BusOpenError` naming interface and channel.
    """
    import can.cli

    resolved = resolve_bus_config(config=config, **{**bus_options_from_args(args), **kwargs})
    known = {key: resolved.pop(key) for key in BUS_OPTION_KEYS if key in resolved}
    namespace = argparse.Namespace(**known, bus_kwargs=resolved)
    try:
        return can.cli.create_bus_from_namespace(namespace)
    except argparse.ArgumentError as exc:
        cause = exc.__cause__ or exc
        raise BusOpenError(known.get("interface"), known.get("channel"),
                           _hint(cause, known.get("interface"))) from cause

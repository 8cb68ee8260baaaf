"""Opening the CAN bus by python-can's own configuration conventions, and frame <-> Message.

Resolution order is python-can's (``can.util.load_config``): explicit arguments, then
``can.rc``, then the ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG``
variables (with a ``_<context>`` suffix first when a context is given), then the config files
(``~/can.conf``, ``/etc/can.conf``, ``~/.can``, ``~/.canrc``; section ``[<context>]`` first,
then ``[default]``). Only when none of them names an interface does rtcore's default apply:
``socketcan``; and a socketcan bus with no channel configured gets ``vcan0`` (python-can's
socketcan default, "", would listen on every CAN interface of the machine).

Failures to open come back as ``BusUnavailableError`` with a message meant for an operator
(what is wrong, what to do), so a daemon can print it and exit instead of a traceback.
"""

from __future__ import annotations

import errno
import sys
from typing import Any

import can
from can.util import load_config, load_environment_config, load_file_config

DEFAULT_INTERFACE = "socketcan"
DEFAULT_CHANNEL = "vcan0"


class BusUnavailableError(RuntimeError):
    """The configured CAN bus cannot be opened; ``str()`` says why and what to do."""


def _interface_configured(config_path: str | None, context: str | None) -> bool:
    # The same sources load_config reads, in the same order; "bustype" is the legacy key.
    sources = [can.rc, load_environment_config(context), load_environment_config()]
    sources += [load_file_config(config_path, context or "default"), load_file_config(config_path)]
    return any(src.get("interface") or src.get("bustype") for src in sources)


def resolve_bus_config(
    interface: str | None = None,
    channel: Any = None,
    bitrate: int | None = None,
    *,
    context: str | None = None,
    config_path: str | None = None,
    **kwargs: Any,
) -> dict[str, Any]:
    """The bus configuration python-can would use, with rtcore's defaults filled in.

    Reads the environment and config files but opens nothing. Raises BusUnavailableError for
    a configuration python-can rejects (unknown interface, bad values).
    """
    given = dict(kwargs)
    for key, value in (("interface", interface), ("channel", channel), ("bitrate", bitrate)):
        if value is not None:
            given[key] = value
    try:
        if "interface" not in given and not _interface_configured(config_path, context):
            given["interface"] = DEFAULT_INTERFACE
        config = dict(load_config(path=config_path, config=given, context=context))
    except can.CanInterfaceNotImplementedError as exc:
        raise BusUnavailableError(
            f"{exc}. Valid python-can interfaces: {', '.join(sorted(can.VALID_INTERFACES))} "
            "(set by argument, CAN_INTERFACE or can.conf)"
        ) from None
    except (ValueError, TypeError) as exc:
        raise BusUnavailableError(f"invalid CAN bus configuration: {exc}") from None
    if config.get("channel") is None and config["interface"] == DEFAULT_INTERFACE:
        config["channel"] = DEFAULT_CHANNEL
    return config


def _explain(config: dict[str, Any], exc: BaseException) -> str:
    where = f"{config.get('interface')} channel {config.get('channel')!r}"
    code = getattr(exc, "errno", None)
    if code is None and isinstance(exc.__cause__, OSError):
        code = exc.__cause__.errno
    if code == errno.EAFNOSUPPORT:
        return (
            f"cannot open {where}: this kernel has no SocketCAN (socket(AF_CAN) failed with "
            f"errno {code}, address family not supported). Without SocketCAN, `rtcore run --sim-plant` "
            "runs the simulated drives in the same process (python-can's 'virtual' interface "
            "joins buses within one process only, so CAN_INTERFACE=virtual cannot reach a "
            "sim-plant in another process); else run on a Linux machine or VM with SocketCAN "
            "and create the interface with tools/vcan_setup.sh."
        )
    if code == errno.ENODEV:
        return (
            f"cannot open {where}: no such network interface. Create it with "
            f"`sudo tools/vcan_setup.sh {config.get('channel')}` (virtual CAN) or bring up "
            "the real CAN adapter (`ip link set can0 up type can bitrate 1000000`)."
        )
    if code == errno.ENETDOWN:
        return f"cannot open {where}: the interface is down (`sudo ip link set up <channel>`)."
    if code in (errno.EPERM, errno.EACCES):
        return f"cannot open {where}: permission denied ({exc})."
    return f"cannot open {where}: {type(exc).__name__}: {exc}"


def open_bus(
    interface: str | None = None,
    channel: Any = None,
    bitrate: int | None = None,
    *,
    context: str | None = None,
    config_path: str | None = None,
    **kwargs: Any,
) -> can.BusABC:
    """Open the CAN bus: arguments left None are resolved as ``resolve_bus_config`` says.

    ``kwargs`` go to the python-can backend (``receive_own_messages``, ``can_filters``, ...).
    Raises BusUnavailableError, never a bare OSError, when the bus cannot be opened.
    """
    config = resolve_bus_config(
        interface, channel, bitrate, context=context, config_path=config_path, **kwargs
    )
    args = dict(config)
    try:
        return can.Bus(
            channel=args.pop("channel"),
            interface=args.pop("interface"),
            ignore_config=True,  # already resolved; don't let python-can merge sources again
            **args,
        )
    except (OSError, can.CanError) as exc:
        raise BusUnavailableError(_explain(config, exc)) from exc


def to_message(frame: tuple[int, bytes]) -> can.Message:
    """A protocol frame ``(arbitration_id, data)`` as a python-can Message (11-bit id)."""
    arbitration_id, data = frame
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def main(argv: list[str] | None = None) -> int:
    """``python -m rtcore.drivers.can.bus [interface [channel]]``: show what the bus resolves to and
    try to open it. Exit status 0 if it opens, 2 (with the reason on stderr) if not."""
    args = list(sys.argv[1:] if argv is None else argv)
    interface = args[0] if args else None
    channel = args[1] if len(args) > 1 else None
    try:
        config = resolve_bus_config(interface, channel)
        print(f"resolved CAN bus configuration: {config}")
        open_bus(interface, channel).shutdown()
    except BusUnavailableError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("bus opened and closed")
    return 0


if __name__ == "__main__":
    sys.exit(main())

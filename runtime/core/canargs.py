"""The CAN bus flags of every command that takes a bus, named as python-can's own tools name them.

python-can's ``can.logger``, ``can.player`` and ``can.viewer`` (``can/cli.py``) take
``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--fd``, ``--data_bitrate``; the
commands here take the same, with their older long names (``--can-interface``,
``--can-channel``, ``--data-bitrate``) kept as aliases. What python-can refuses at parse time is
refused here at parse time too, as one line with exit status 2:

- an interface python-can does not know (``can.VALID_INTERFACES``; python-can lists them as
  the flag's ``choices``);
- a ``--can-context`` section found neither in python-can's config files (``~/.canrc``,
  ``/etc/can.conf``, ...: ``can.util.CONFIG_FILES``) nor in the environment
  (``CAN_CONFIG_<SECTION>``, ``CAN_INTERFACE_<SECTION>``, ...).

Only this module and the edge commands import it; it imports python-can (an edge dependency),
so the training side never does.
"""

from __future__ import annotations

import argparse
import configparser
import os

import can

from . import config as cfg
from .cliargs import key_value, ranged

# python-can's environment variables for a context (can.util.load_environment_config).
CONTEXT_ENV_PREFIXES = ("CAN_CONFIG_", "CAN_INTERFACE_", "CAN_CHANNEL_", "CAN_BITRATE_")


def valid_interfaces() -> list[str]:
    """python-can's interface names (its own list, plus any registered by a plugin)."""
    return sorted(can.VALID_INTERFACES)


def interface_name(text: str) -> str:
    """An argparse ``type``: ``text`` if python-can knows the interface, else a one-line error
    listing the ones it does."""
    name = text.strip()
    known = valid_interfaces()
    if name not in known:
        raise argparse.ArgumentTypeError(
            f"{text!r}: not a python-can interface; one of {', '.join(known)}"
        )
    return name


def config_file_sections() -> set[str]:
    """The sections of python-can's config files (the files ``can.util.load_file_config`` reads)."""
    parser = configparser.ConfigParser()
    try:
        parser.read([os.path.expanduser(path) for path in can.util.CONFIG_FILES])
    except configparser.Error:  # a file python-can could not read either: no sections known
        return set()
    return set(parser.sections())


def context_name(text: str) -> str:
    """An argparse ``type`` for ``--can-context``: a section python-can's configuration has (a
    config file section or ``CAN_*_<SECTION>`` in the environment), else one line saying where
    it looked."""
    name = text.strip()
    if not name:
        raise argparse.ArgumentTypeError("empty section name")
    in_env = any(f"{prefix}{name}" in os.environ for prefix in CONTEXT_ENV_PREFIXES)
    if name in config_file_sections() or in_env:
        return name
    files = ", ".join(can.util.CONFIG_FILES) or "none"
    raise argparse.ArgumentTypeError(
        f"{name!r}: no section [{name}] in python-can's config files ({files}) and no "
        f"CAN_CONFIG_{name} / CAN_INTERFACE_{name} / CAN_CHANNEL_{name} in the environment"
    )


def add_can_args(
    parser: argparse.ArgumentParser, *, dbc_default: str | None = None
) -> argparse._ArgumentGroup:
    """The bus flags of ``stlstm-run`` (and of any command that opens a bus through python-can):
    dests ``can_interface``, ``can_channel``, ``can_context``, ``bitrate``, ``fd``,
    ``data_bitrate``, ``can_arg`` (and ``dbc`` when ``dbc_default`` is given)."""
    bus = parser.add_argument_group(
        "CAN bus (python-can's flag names; flags given win over python-can's configuration)"
    )
    bus.add_argument(
        "-i",
        "--interface",
        "--can-interface",
        dest="can_interface",
        type=interface_name,
        metavar="NAME",
        help="python-can interface: socketcan, virtual, pcan, kvaser, ... "
        "(python-can's list; default: python-can's configuration, else "
        "socketcan)",
    )
    bus.add_argument(
        "-c",
        "--channel",
        "--can-channel",
        dest="can_channel",
        metavar="CHANNEL",
        help="CAN channel (default: python-can's configuration, else vcan0)",
    )
    bus.add_argument(
        "--can-context",
        type=context_name,
        metavar="SECTION",
        help="the section of python-can's config file (~/.canrc, /etc/can.conf) "
        "and CAN_CONFIG_<SECTION> to read (default: [default]); a section found "
        "in neither is refused",
    )
    bus.add_argument(
        "-b",
        "--bitrate",
        type=ranged(cfg.BITRATE),
        metavar="BIT/S",
        help="bus bitrate, for interfaces that set it (default: the interface's "
        "or python-can's configuration)",
    )
    bus.add_argument("--fd", action="store_true", help="open the bus as CAN FD")
    bus.add_argument(
        "--data-bitrate",
        "--data_bitrate",
        dest="data_bitrate",
        type=ranged(cfg.BITRATE),
        metavar="BIT/S",
        help="CAN FD data-phase bitrate (with --fd)",
    )
    bus.add_argument(
        "--can-arg",
        type=key_value,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a backend option for can.Bus (repeatable; as python-can's "
        "--bus-kwargs: --can-arg receive_own_messages=true)",
    )
    if dbc_default is not None:
        bus.add_argument(
            "--dbc",
            metavar="PATH",
            default=dbc_default,
            help="the steering DBC: STEERING_CMD and STEERING_STATUS with the "
            "signals the runtime sets, checked by name and layout",
        )
    return bus

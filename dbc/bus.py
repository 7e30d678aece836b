"""Open a python-can bus from a short spec string, honouring python-can's own configuration.

Spec forms (the ``--bus`` option of every command):

``virtual`` / ``virtual:NAME``
    python-can's in-process virtual bus (the default; channel ``tubesteer`` when none is given).
``socketcan:vcan0``, ``socketcan:can0``
    Linux SocketCAN; the bit rate is the link's (``ip link set can0 type can bitrate 500000``).
``udp_multicast`` / ``udp_multicast:GROUP``
    python-can's UDP multicast bus; the default group is python-can's IPv4 one (239.74.163.2).
``INTERFACE:CHANNEL``
    any other python-can interface, e.g. ``pcan:PCAN_USBBUS1``, ``kvaser:0``,
    ``slcan:/dev/ttyACM0``.
``...,key=value,...``
    extra keyword arguments for the interface, e.g. ``virtual:x,preserve_timestamps=true``.
``config`` / ``config:CONTEXT``
    everything from python-can's configuration: ``~/.canrc`` / ``~/.can`` / ``/etc/can.conf``
    (section ``[default]`` or ``[CONTEXT]``) and the variables ``CAN_INTERFACE``, ``CAN_CHANNEL``,
    ``CAN_BITRATE``, ``CAN_CONFIG``.

Whatever the spec leaves out (for example ``bitrate``) python-can fills in from its configuration
file and environment, as ``can.Bus`` always does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can

DEFAULT_SPEC = "virtual"
DEFAULT_VIRTUAL_CHANNEL = "tubesteer"
DEFAULT_MULTICAST_GROUP = "239.74.163.2"
DEFAULT_BITRATE = 500_000


def _parse_value(text: str) -> object:
    lowered = text.lower()
    if lowered in ("true", "yes", "on"):
        return True
    if lowered in ("false", "no", "off"):
        return False
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


@dataclass(frozen=True)
class BusSpec:
    """A parsed ``--bus`` spec."""

    interface: str | None
    channel: str | None
    options: dict[str, object] = field(default_factory=dict)
    config_context: str | None = None

    @classmethod
    def parse(cls, spec: str | None) -> BusSpec:
        text = (spec or DEFAULT_SPEC).strip()
        head, *extras = text.split(",")
        options: dict[str, object] = {}
        for item in extras:
            key, sep, value = item.partition("=")
            if not sep or not key.strip():
                raise ValueError(f"bus spec {text!r}: option {item!r} is not key=value")
            options[key.strip()] = _parse_value(value.strip())
        interface, _, channel = head.partition(":")
        interface, channel = interface.strip(), channel.strip() or None
        if not interface:
            raise ValueError(f"bus spec {text!r} names no interface")
        if interface == "config":
            return cls(None, None, options, config_context=channel)
        if interface not in can.VALID_INTERFACES:
            known = ", ".join(sorted(can.VALID_INTERFACES))
            raise ValueError(f"bus spec {text!r}: unknown python-can interface {interface!r} "
                             f"(known: {known})")
        if channel is None and interface == "virtual":
            channel = DEFAULT_VIRTUAL_CHANNEL
        if channel is None and interface == "udp_multicast":
            channel = DEFAULT_MULTICAST_GROUP
        return cls(interface, channel, options)

    def __str__(self) -> str:
        if self.interface is None:
            head = "config" + (f":{self.config_context}" if self.config_context else "")
        else:
            head = self.interface + (f":{self.channel}" if self.channel else "")
        return ",".join([head, *(f"{k}={v}" for k, v in self.options.items())])


def open_bus(spec: str | BusSpec | None = None, *, bitrate: int | None = None,
             **kwargs: object) -> can.BusABC:
    """Open the bus named by ``spec`` (see the module docstring).

    ``bitrate`` and ``kwargs`` override both the spec's options and python-can's configuration.
    """
    parsed = spec if isinstance(spec, BusSpec) else BusSpec.parse(spec)
    args: dict[str, object] = dict(parsed.options)
    args.update(kwargs)
    if bitrate is not None:
        args["bitrate"] = bitrate
    if parsed.interface is None:
        return can.Bus(config_context=parsed.config_context, **args)
    return can.Bus(interface=parsed.interface, channel=parsed.channel, **args)

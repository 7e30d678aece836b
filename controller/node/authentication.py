"""Where the controller keeps what authenticates its steering commands and the driver's
requests (:mod:`dbc.secoc`).

``[secoc]`` in the controller's configuration names the files; the shell reads them with
:func:`command_authentication` and :func:`request_record` before the bus is opened. The node's
sender signs every SteeringCommand with the key and sends the freshness syncs; its receiver
takes the car's DriverRequest frames only authenticated, and with the record it refuses after a
restart what it accepted before.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dbc.secoc import AcceptedFreshness, FreshnessReservation, SecOcSender, read_key

#: the message the controller authenticates
COMMAND_MESSAGE = "SteeringCommand"


@dataclass(frozen=True)
class SecOcParams:
    """``[secoc]``: ``key_file``, the AES-128 key as 32 hex digits in a file only its owner may
    read (empty: the commands carry no MAC, and an EPS that checks them follows none);
    ``freshness_file``, where the freshness values handed out are reserved, so that a restart
    never reuses one (empty: the freshness starts at 0, which an EPS that heard this
    controller before refuses until the EPS restarts without a record of what it took);
    ``accepted_file``, where a bound on the freshness of the driver's requests taken is
    recorded, so that after a restart none of them is taken again (empty: a restarted
    controller can be synchronised by a replayed sync of an earlier session); written once at
    the start, so a path that cannot be written is refused before the bus is opened."""

    key_file: str = ""
    freshness_file: str = ""
    accepted_file: str = ""

    def __post_init__(self) -> None:
        for name in ("freshness_file", "accepted_file"):
            if getattr(self, name) and not self.key_file:
                raise ValueError(f"secoc.{name} without secoc.key_file: there is nothing to "
                                 f"keep fresh")
        if self.accepted_file and self.accepted_file == self.freshness_file:
            raise ValueError("secoc.accepted_file must not be secoc.freshness_file: each keeps "
                             "its own count")


def command_authentication(params: SecOcParams) -> SecOcSender | None:
    """The sender side of ``params`` (None without a key file); raises
    :class:`dbc.secoc.KeyFileError` (a ValueError) naming a key file it refuses, ValueError or
    OSError for a freshness file it cannot use."""
    if not params.key_file:
        return None
    reservation = (FreshnessReservation(Path(params.freshness_file))
                   if params.freshness_file else None)
    sender = SecOcSender(read_key(params.key_file), reservation)
    # the first block of freshness reserved now: a file that cannot hold it is refused before
    # the bus is opened (a later block that cannot be written faults the node: a value must
    # not be used twice)
    sender.peek(COMMAND_MESSAGE)
    return sender


def request_record(params: SecOcParams) -> AcceptedFreshness | None:
    """The record of the driver's requests taken (None without an accepted file); raises
    ValueError naming a file that holds no record, OSError for one that cannot be read."""
    return AcceptedFreshness(params.accepted_file) if params.accepted_file else None

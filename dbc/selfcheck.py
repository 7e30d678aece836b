"""Round-trip every DBC message through the codec and a bus: the foundation's self-check.

``python -m dbc --bus SPEC`` opens two handles on the bus, sends each message packed at its
signals' minimum, mid-range and maximum values from one, receives it on the other, checks it and
compares the values to one resolution step.
"""

from __future__ import annotations

import argparse
import secrets
import sys
import uuid

import can

from dbc.bus import BusSpec, open_bus
from dbc.codec import Decoded, Receiver, Sender, VehicleDatabase, load_database
from dbc.secoc import KEY_BYTES, SecOcReceiver, SecOcSender


def _points(db: VehicleDatabase, name: str) -> list[dict[str, float]]:
    sigs = db.spec(name).payload_signals
    def on_grid(s, f):  # the mid-range point rounded to the signal's resolution
        return s.minimum + round(f * (s.maximum - s.minimum) / s.scale) * s.scale

    return [{s.name: min(on_grid(s, f), s.maximum) for s in sigs} for f in (0.0, 0.5, 1.0)]


def round_trip(db: VehicleDatabase, tx_bus: can.BusABC, rx_bus: can.BusABC,
               timeout_s: float = 2.0) -> list[str]:
    """Send every message three times, the secured ones authenticated with a throwaway key and
    after their syncs; return one line per message, raising on a mismatch."""
    key = secrets.token_bytes(KEY_BYTES)
    tx = Sender(db, authentication=SecOcSender(key))
    rx = Receiver(db, authentication=SecOcReceiver(key))
    lines = []
    for spec in db.messages:
        worst = 0.0
        for values in _points(db, spec.name):
            for frame in [*tx.sync_frames(spec.name), tx.pack(spec.name, values)]:
                tx_bus.send(frame)
                msg = rx_bus.recv(timeout=timeout_s)
                if msg is None:
                    raise RuntimeError(f"{spec.name}: nothing received within {timeout_s} s")
                got = rx.check(msg)
                if not isinstance(got, Decoded):
                    raise RuntimeError(f"{spec.name}: rejected: {got.reason.value} "
                                       f"({got.detail})")
            for s in spec.payload_signals:
                err = abs(got.values[s.name] - values[s.name])
                if err > s.scale:
                    raise RuntimeError(f"{spec.name}.{s.name}: sent {values[s.name]}, "
                                       f"got {got.values[s.name]}")
                worst = max(worst, err / s.scale)
        cycle = f"{spec.cycle_time_s * 1000:.0f} ms" if spec.cycle_time_s else "event"
        lines.append(f"  0x{spec.frame_id:03X} {spec.name:<24} {cycle:>6}  "
                     f"{len(spec.payload_signals)} signals  ok (worst error "
                     f"{worst:.2f} resolution steps)")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dbc", description=__doc__.splitlines()[0])
    parser.add_argument("--bus", default=None,
                        help="bus spec (default: a fresh in-process virtual channel)")
    parser.add_argument("--dbc", default=None, help="DBC file (default: the packaged one)")
    args = parser.parse_args(argv)
    spec = args.bus or f"virtual:selfcheck-{uuid.uuid4().hex[:8]}"
    db = load_database(args.dbc)
    print(f"DBC: {len(db.messages)} messages; bus: {BusSpec.parse(spec)}")
    with open_bus(spec) as tx_bus, open_bus(spec) as rx_bus:
        try:
            lines = round_trip(db, tx_bus, rx_bus)
        except RuntimeError as exc:
            print(f"round trip FAILED: {exc}", file=sys.stderr)
            return 1
    print("\n".join(lines))
    print(f"round trip: all {len(lines)} messages ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())

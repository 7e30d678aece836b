"""What authenticating SteeringCommand costs per frame (``python -m tools.secoc_bench``;
``make bench``). Not a test.

Per frame, median and p99 over ``--frames`` frames [us]: the controller packing a command with
and without the key (the MAC and the sync it sends every 25 frames included), the EPS checking
one with and without the key, and the EPS refusing a forged one (a frame without the key costs
the receiver one CMAC for the frame and one per block of its replay look-back: the cost of a
flood of forgeries), and the EPS checking with a record of what it took
(:class:`dbc.secoc.AcceptedFreshness`, in a temporary directory: one synced write every 16
frames, which the p99 and the frames that wrote show).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np

from dbc.codec import Receiver, Sender, load_database
from dbc.secoc import AcceptedFreshness, SecOcReceiver, SecOcSender
from tools.qp_bench import machine

KEY = bytes(range(16))


def _times_us(fn: Callable[[int], object], n: int) -> dict[str, float]:
    t = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        t[i] = time.perf_counter() - t0
    t *= 1e6
    return {"p50_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99))}


def _commands(tx: Sender, n: int) -> list[can.Message]:
    out: list[can.Message] = []
    for i in range(n):
        out += tx.sync_frames("SteeringCommand", timestamp=0.02 * i)
        out.append(tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 1e-4 * (i % 50)},
                           timestamp=0.02 * i))
    return out


def bench(frames: int) -> dict:
    db = load_database()
    values = {"SteerEnable": 1, "SteerAngleCmd": 0.01}
    result: dict = {"frames": frames, "machine": machine()}
    for label, auth in (("without_key", None), ("with_key", SecOcSender(KEY))):
        tx = Sender(db, authentication=auth)

        def pack(i: int, tx: Sender = tx) -> None:
            tx.sync_frames("SteeringCommand", timestamp=0.02 * i)
            tx.pack("SteeringCommand", values, timestamp=0.02 * i)

        result[f"pack_{label}"] = _times_us(pack, frames)
    for label, key in (("without_key", None), ("with_key", KEY)):
        sent = _commands(Sender(db, authentication=None if key is None else SecOcSender(key)),
                         frames)
        rx = Receiver(db, authentication=None if key is None else SecOcReceiver(key))
        result[f"check_{label}"] = _times_us(lambda i, rx=rx, sent=sent: rx.check(sent[i]),
                                             len(sent))
    sent = _commands(Sender(db, authentication=SecOcSender(KEY)), frames)
    with tempfile.TemporaryDirectory() as tmp:
        record = AcceptedFreshness(Path(tmp) / "accepted")
        rx = Receiver(db, authentication=SecOcReceiver(KEY, record))
        result["check_with_record"] = _times_us(lambda i: rx.check(sent[i]), len(sent))
        writes = _commands(Sender(db, authentication=SecOcSender(KEY)), frames)
        rx = Receiver(db, authentication=SecOcReceiver(KEY, AcceptedFreshness(
            Path(tmp) / "every", ahead=1)))  # every frame moves the bound: the write's cost
        result["check_writing_the_record"] = _times_us(lambda i: rx.check(writes[i]),
                                                        min(len(writes), 2000))
    genuine = _commands(Sender(db, authentication=SecOcSender(KEY)), 300)
    rx = Receiver(db, authentication=SecOcReceiver(KEY))
    for f in genuine:
        rx.check(f)
    forger = Sender(db, channel="intruder")
    forged = [forger.pack("SteeringCommand", values, timestamp=6.0 + 1e-4 * i)
              for i in range(frames)]
    result["check_forged_with_key"] = _times_us(lambda i: rx.check(forged[i]), frames)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20_000, help="frames per measurement")
    parser.add_argument("--json", default="bench/secoc.json", metavar="FILE",
                        help="where to write the result (default bench/secoc.json)")
    args = parser.parse_args(argv)
    if not 100 <= args.frames <= 1_000_000:
        print(f"error: --frames {args.frames}: want 100 <= FRAMES <= 1000000", file=sys.stderr)
        return 2
    result = bench(args.frames)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    for name in ("pack", "check"):
        a, b = result[f"{name}_without_key"], result[f"{name}_with_key"]
        print(f"{name}: {a['p50_us']:.1f} / {a['p99_us']:.1f} us without the key, "
              f"{b['p50_us']:.1f} / {b['p99_us']:.1f} us with it (p50 / p99)")
    r, w = result["check_with_record"], result["check_writing_the_record"]
    print(f"check with a record: {r['p50_us']:.1f} / {r['p99_us']:.1f} us; a frame that moves "
          f"the bound: {w['p50_us']:.0f} / {w['p99_us']:.0f} us")
    f = result["check_forged_with_key"]
    print(f"a forged frame refused: {f['p50_us']:.1f} / {f['p99_us']:.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Cost of MAVLink 2 signing per frame, against packing and parsing the same frame unsigned.

    python -m tools.bench.signing [--frames 20000] [--repeats 5]

Measured on SET_POSITION_TARGET_LOCAL_NED (the ground station's most frequent message) and
HEARTBEAT: pymavlink pack (baseline), pack + sign, verify alone, and our FrameParser decoding
a datagram with and without signature verification. Best of `repeats` runs, µs per frame.
"""
from __future__ import annotations

import argparse
import time

from protocol.clock import VirtualScheduler
from protocol.codec import FrameParser, mavlink, new_mav
from protocol.netsim import DEFAULT_EPOCH_S
from protocol.signing import Signing

KEY = bytes(range(32))


def _messages():
    return {
        "SET_POSITION_TARGET_LOCAL_NED": mavlink.MAVLink_set_position_target_local_ned_message(
            1000, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DC0, 1.5, -2.25, -5.0, 0.3, -0.2, 0.0, 0, 0, 0, 0.1, 0),
        "HEARTBEAT": mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                       mavlink.MAV_STATE_ACTIVE, 3),
    }


def _best_us(fn, n: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def bench(frames: int, repeats: int) -> dict:
    out = {}
    for name, msg in _messages().items():
        sched = VirtualScheduler(1.0)
        link = Signing(KEY, sched, DEFAULT_EPOCH_S).link()
        mav = new_mav(255, 190)

        def pack():
            for _ in range(frames):
                msg.pack(mav)

        def pack_sign():
            sign = link.sign
            for _ in range(frames):
                sign(msg.pack(mav))

        unsigned = msg.pack(mav)
        # Fresh signed frames for every verification run (a frame verified twice is a replay).
        batches = [[link.sign(unsigned) for _ in range(frames)] for _ in range(repeats)]
        runs = iter(batches)

        def verify():
            check = Signing(KEY, sched, DEFAULT_EPOCH_S).verifier.check
            for frame in next(runs):
                check(frame, 1.0)

        def parse_unsigned():
            parser = FrameParser(True)
            for _ in range(frames):
                parser.feed(unsigned, 1.0)

        parse_runs = iter([[link.sign(unsigned) for _ in range(frames)] for _ in range(repeats)])

        def parse_signed():
            parser = FrameParser(True, verifier=Signing(KEY, sched, DEFAULT_EPOCH_S).verifier)
            for frame in next(parse_runs):
                assert parser.feed(frame, 1.0)

        out[name] = {"bytes_unsigned": len(unsigned), "bytes_signed": len(batches[0][0]),
                     "pack_us": _best_us(pack, frames, repeats), "pack_sign_us": _best_us(pack_sign, frames, repeats),
                     "verify_us": _best_us(verify, frames, repeats),
                     "parse_unsigned_us": _best_us(parse_unsigned, frames, repeats),
                     "parse_verify_us": _best_us(parse_signed, frames, repeats)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_signing", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if args.frames < 1 or args.repeats < 1:
        ap.error("--frames and --repeats must be at least 1")
    for name, r in bench(args.frames, args.repeats).items():
        print(f"{name} ({r['bytes_unsigned']} B, signed {r['bytes_signed']} B)")
        print(f"  pack (baseline)        {r['pack_us']:6.2f} us")
        print(f"  pack + sign            {r['pack_sign_us']:6.2f} us  (+{r['pack_sign_us'] - r['pack_us']:.2f})")
        print(f"  verify alone           {r['verify_us']:6.2f} us")
        print(f"  parse (unsigned)       {r['parse_unsigned_us']:6.2f} us")
        print(f"  parse + verify         {r['parse_verify_us']:6.2f} us  "
              f"(+{r['parse_verify_us'] - r['parse_unsigned_us']:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

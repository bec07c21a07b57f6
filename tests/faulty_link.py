"""A link fault-model plug-in with a bug that shows after a while (tests/system/test_shutdown_keeps_logs.py):
user code that raises mid-flight inside the ground station's send path, a real error path."""


class RaisesAfter:
    def __init__(self, after_s: float) -> None:
        self.after_s = float(after_s)

    def transmit(self, datagram: bytes, now: float, rng):
        if now >= self.after_s:
            raise RuntimeError(f"faulty_link plug-in: broken at t = {now:.2f} s")
        return [(now, datagram)]

"""A stand-in for ``bevhil run`` under systemd: a real loop on time.monotonic().

Used by the deployment tests as a child process started with NOTIFY_SOCKET
(and WATCHDOG_USEC) set, the way systemd starts Type=notify services. It uses
only the public notification API, so ``bevhil run`` can replace it later in an
integration test with the same assertions:

* warm-up (sleep), with EXTEND_TIMEOUT_USEC and STATUS=warming up, then READY=1;
* a fixed-period loop that calls WatchdogPinger.tick(now) and LoopStatus.tick(...)
  every cycle, so the watchdog pings come from the loop itself;
* SIGUSR1: the loop stalls (sleeps ``--stall`` seconds inside the loop, after
  announcing STATUS=stalled), so the pings stop for that long;
* SIGTERM: STOPPING=1, then exit 0.

Run: python fake_service.py [--warmup S] [--period S] [--stall S] [--status-period S]
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

from bevhil.rt.sdnotify import LoopStatus, Notifier, WatchdogPinger


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warmup", type=float, default=0.3)
    ap.add_argument("--period", type=float, default=0.002)
    ap.add_argument("--stall", type=float, default=1.0)
    ap.add_argument("--status-period", type=float, default=0.25)
    args = ap.parse_args(argv)

    flags = {"stop": False, "stall": False}

    def on_term(signum, frame):
        flags["stop"] = True

    def on_usr1(signum, frame):
        flags["stall"] = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGUSR1, on_usr1)

    notifier = Notifier.from_environment(unset_environment=True)
    notifier.extend_timeout(30.0)
    notifier.status("warming up")
    time.sleep(args.warmup)  # stands in for the numba compile and bus set-up
    notifier.ready("running")

    pinger = WatchdogPinger(notifier)
    status = LoopStatus(notifier, period=args.status_period)
    period = args.period
    due = time.monotonic()
    late_max = 0.0
    cycles = 0
    while not flags["stop"]:
        now = time.monotonic()
        late = now - due
        if late > late_max:
            late_max = late
        if flags["stall"]:
            flags["stall"] = False
            notifier.status("stalled")
            time.sleep(args.stall)  # the loop is stuck: no ticks, so no pings
            now = time.monotonic()
            due = now
        pinger.tick(now)
        if status.tick(now, "running", 0.8 - cycles * 1e-6, late_max, 0):
            late_max = 0.0
        cycles += 1
        due += period
        left = due - time.monotonic()
        if left > 0:
            time.sleep(left)
    notifier.stopping("stopping: flushing")
    notifier.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Run a device simulator as its own process, on a pseudo-terminal or a TCP port.

    python -m simulators grbl --pty            # prints the device path, e.g. /dev/pts/7
    python -m simulators ne1000 --tcp 5001     # then open socket://localhost:5001
    python -m simulators pulsegen --pty --fault slow

Production drivers and third-party clients then talk to it unchanged. Stops on Ctrl-C, or after
--max-seconds.
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import sys
import time
import tty

import simulators


def _pump(sim, read_host, write_host, deadline):
    """Move bytes host -> simulator -> host until the deadline or the host hangs up."""
    while deadline is None or time.monotonic() < deadline:
        r, _, _ = select.select([read_host], [], [], 0.005)
        if r:
            data = read_host()
            if not data:
                return
            sim.feed(data)
        out = sim.read(4096)
        if out:
            write_host(out)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m simulators", description=__doc__.splitlines()[0])
    ap.add_argument("kind", choices=simulators.KINDS)
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    where.add_argument("--tcp", type=int, metavar="PORT", help="serve on localhost:PORT")
    ap.add_argument("--fault", action="append", default=[], help="inject a fault (repeatable)")
    ap.add_argument("--max-seconds", type=float, help="stop after this long")
    args = ap.parse_args(argv)
    sim = simulators.make(args.kind, set(args.fault))
    deadline = time.monotonic() + args.max_seconds if args.max_seconds else None
    try:
        if args.pty:
            master, slave = os.openpty()
            tty.setraw(slave)
            print(os.ttyname(slave), flush=True)

            class Host:
                def fileno(self):
                    return master

                def __call__(self):
                    try:
                        return os.read(master, 4096)
                    except OSError:
                        return b""
            _pump(sim, Host(), lambda b: os.write(master, b), deadline)
        else:
            srv = socket.socket()
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind(("127.0.0.1", args.tcp))
            srv.listen(1)
            print(f"socket://localhost:{args.tcp}", flush=True)
            srv.settimeout(args.max_seconds)
            conn, _ = srv.accept()

            class Sock:
                def fileno(self):
                    return conn.fileno()

                def __call__(self):
                    try:
                        return conn.recv(4096)
                    except OSError:
                        return b""
            _pump(sim, Sock(), conn.sendall, deadline)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())

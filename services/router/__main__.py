"""``python -m services.router --listen tcp/127.0.0.1:7447``: a Zenoh router until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import sys

from common.zenoh_session import ZenohConfig, open_session
from services.runtime import stop_event


def main() -> int:
    p = argparse.ArgumentParser(prog="python -m services.router", description=__doc__)
    p.add_argument("--listen", action="append", required=True, metavar="ENDPOINT")
    args = p.parse_args()
    stop = stop_event()
    with open_session(ZenohConfig(mode="router", connect=[], listen=args.listen)):
        print(f"router listening on {', '.join(args.listen)}", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``odvs-bridge``: the robot bridge process (not built yet)."""
from __future__ import annotations

import sys


def main(argv=None) -> int:
    print("odvs-bridge: the robot bridge (lease arbiter, watchdog, drivers) is not built yet.", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

"""``python -m tests.contract.owner ENDPOINT NAME``: an owner of motion that holds
``lap/<cell>/alive/NAME`` until it is killed (the contract suite kills it with SIGKILL)."""

from __future__ import annotations

import sys
import time

import zenoh

from lap_common.bus import keys
from lap_common.bus.zenoh_config import client_config


def main(argv: list[str]) -> int:
    endpoint, name = argv
    session = zenoh.open(client_config([endpoint], env={}))
    token = session.liveliness().declare_token(keys.alive(name))
    try:
        while True:
            time.sleep(1.0)
    finally:  # a clean exit (SIGINT) undeclares; SIGKILL leaves the router to notice
        token.undeclare()
        session.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

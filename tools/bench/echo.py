"""The baseline of `swarm bench latency`: a Zenoh echo that republishes every sample of one key,
payload unchanged, on another key.

It is the smallest Python program with the same shape as a peer's path (a callback subscriber, then a
`put` on an express publisher), so the round trip through it is what Zenoh and the Python binding
cost on this machine; whatever a peer adds on top is the peer's own.

    python -m tools.bench.echo --listen tcp/127.0.0.1:17502 --connect tcp/127.0.0.1:17500 \\
        --key-in bench/x/ping --key-out bench/x/pong
"""

from __future__ import annotations

import argparse
import sys

import zenoh

from runtime.net import add_net_args, net_options
from runtime.program import Program


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench.echo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--key-in", required=True, help="key to subscribe to")
    parser.add_argument("--key-out", required=True, help="key to republish on")
    add_net_args(parser)
    args = parser.parse_args(argv)
    with Program(net_options(args)) as program:
        publisher = program.declare(program.session.declare_publisher(args.key_out, express=True))

        def echo(sample: zenoh.Sample) -> None:
            publisher.put(sample.payload)

        program.declare(program.session.declare_subscriber(args.key_in, echo))
        program.stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())

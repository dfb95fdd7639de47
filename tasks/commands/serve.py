"""`boxgrasp serve NAME`: serve an estimator (built-in or plug-in) over the remote protocol.

Any name `--estimator` takes ("rgbd", "pkg.module:Class", an installed package's name) is
built here with its `--estimator-arg` settings and answered over WebSocket + msgpack
(`perception.remote.protocol`, docs/remote_estimator.md); evaluate it from anywhere with
`boxgrasp eval --estimator ws://HOST:PORT`. It binds to 127.0.0.1 (this machine only)
unless --host says otherwise, and prints where it listens.
"""

from __future__ import annotations

import argparse

__all__ = ["NAME", "HELP", "add_arguments", "run"]

NAME = "serve"
HELP = "serve an estimator to other processes (ws://HOST:PORT, for --estimator ws://...)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The estimator's name, --host, --port, --estimator-arg."""
    parser.add_argument(
        "estimator",
        metavar="NAME",
        help="an estimator name as --estimator takes it (rgbd, boxdreamer+rgbd, "
        "pkg.module:Class, ...)",
    )
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to bind (127.0.0.1: this machine only; 0.0.0.0: every interface, "
        "anyone who reaches the port can use it)",
    )
    parser.add_argument("--port", type=int, default=8765, help="port (8765; 0: a free one)")
    parser.add_argument(
        "--detector",
        action="store_true",
        help="NAME is a detector (perception.detectors: pkg.module:Class or a registered "
        "name), for --detector ws://HOST:PORT",
    )
    parser.add_argument(
        "--transport",
        choices=("ws", "tcp"),
        default="ws",
        help="ws: WebSocket, binary frames (ws://HOST:PORT); tcp: the same messages "
        "length-prefixed on plain TCP (tcp://HOST:PORT), cheaper for large images (ws)",
    )
    parser.add_argument(
        "--estimator-arg",
        action="append",
        default=[],
        metavar="NAME.KEY=VALUE",
        help="a setting for the estimator's constructor, as in `boxgrasp eval` (repeatable)",
    )


def run(args: argparse.Namespace) -> int:
    """Build the estimator, then serve it until interrupted (Ctrl-C)."""
    import sys

    from perception.estimators.base import make_estimator, split_refinements
    from perception.remote.protocol import PROTOCOL_VERSION, make_server
    from perception.remote.served import Served
    from tasks.commands.eval import parse_estimator_args
    from tasks.exceptions import ConfigError

    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be in 0..65535, got {args.port}")
    name = args.estimator
    base = split_refinements(name)[0]
    settings = parse_estimator_args(args.estimator_arg)
    other = sorted(set(settings) - {base})
    if other:
        raise ConfigError(
            f"--estimator-arg names {other}; this serves {base!r} (give {base}.KEY=VALUE)"
        )
    kwargs = settings.get(base, {})
    if args.detector:
        from perception.detectors.base import make_detector
        from perception.remote.served import ServedDetector

        served = ServedDetector(make_detector(name, **kwargs), name, kwargs)
    else:
        served = Served(make_estimator(name, **kwargs), name, kwargs)

    def log(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    try:
        server = make_server(served, args.host, args.port, log, args.transport)
    except OSError as exc:
        raise ConfigError(
            f"cannot listen on {args.host}:{args.port} ({exc.strerror or exc}); is the port "
            "taken? choose another --port (0: a free one)"
        ) from exc
    with server:
        host, port = server.socket.getsockname()[:2]
        where = (
            "this machine only"
            if args.host in ("127.0.0.1", "localhost", "::1")
            else ("every machine that reaches this port")
        )
        print(
            f"serving {name} on {args.transport}://{host}:{port} (protocol {PROTOCOL_VERSION}; "
            "bound to "
            f"{args.host}: {where}); Ctrl-C stops",
            flush=True,
        )
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            log("stopped")
    return 0

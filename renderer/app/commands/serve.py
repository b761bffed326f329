"""Serve the local web page: upload a song, choose style and dancer, play and download the video.

Binds to 127.0.0.1 (this machine only) unless --host says otherwise; off loopback it prints an
address with an access token, and only requests that carry it are answered. Jobs run one at a
time (at most 8 wait); uploads are limited in size and deleted when their job ends. Nothing is
loaded from outside. Open the address it prints in a browser; Ctrl-C stops it.
"""

from __future__ import annotations


def add_arguments(p):
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 serves the whole network, "
        "and then the printed address carries an access token that every request needs)",
    )
    p.add_argument("--port", type=int, default=7860, help="port (default 7860; 0 picks a free one)")
    p.add_argument(
        "--max-upload-mb",
        type=float,
        default=200.0,
        metavar="MB",
        help="largest file a user may upload (default 200 MB)",
    )
    p.add_argument(
        "--allow-host",
        action="append",
        default=[],
        metavar="NAME",
        help="off loopback, another host name the page may be reached by (besides IP addresses, "
        "the --host value and this machine's names); may be repeated",
    )


def run(args):
    from generator.contract.errors import InputError
    from renderer.app.web import serve

    if not 0 <= args.port <= 65535:
        raise InputError(None, f"--port must be between 0 and 65535, got {args.port}")
    if not args.max_upload_mb > 0:
        raise InputError(None, f"--max-upload-mb must be positive, got {args.max_upload_mb}")
    serve(args.host, args.port, args.max_upload_mb, tuple(args.allow_host))  # a stop signal: 128 + signal

"""``densitrack`` command line: ``densitrack serve [--host H] [--port P]``."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    from service import __version__

    parser = argparse.ArgumentParser(prog="densitrack", description="densitrack HTTP service")
    parser.add_argument("--version", action="version", version=f"densitrack {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    serve = sub.add_parser("serve", help="serve the HTTP API (settings also from DENSITRACK_* env vars)")
    serve.add_argument("--host", help="interface to bind (default DENSITRACK_HOST or 127.0.0.1)")
    serve.add_argument("--port", type=int, help="port (default DENSITRACK_PORT or 8000)")
    serve.add_argument("--workers", type=int, help="solver worker processes (default: CPUs available)")
    check = sub.add_parser("healthcheck", help="exit 0 when the local service answers /healthz (for containers)")
    check.add_argument("--port", type=int, help="port (default DENSITRACK_PORT or 8000)")
    check.add_argument("--timeout", type=float, default=4.0)
    args = parser.parse_args(argv)
    if args.command == "healthcheck":
        return healthcheck(args.port, args.timeout)

    from service.runtime.launch import prestart
    from service.settings import Settings

    overrides = {k: v for k, v in vars(args).items() if k in ("host", "port", "workers") and v is not None}
    settings = Settings(**overrides)
    # the first interactive worker (the proof of readiness) imports its modules while this
    # process imports the app (forked workers: the zygote does, once for all); on 2 cores, one
    # more beside it would slow both
    prestart(
        min(1, settings.interactive_workers), settings.solve_threads, warm=False, start_method=settings.worker_start
    )

    import uvicorn

    from service.app import create_app
    from service.logs import logging_config

    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=logging_config(settings.log_level, settings.log_format),
        proxy_headers=True,
    )
    return 0


def healthcheck(port: int | None, timeout: float) -> int:
    """GET /healthz on the loopback with the standard library only (no curl in the image)."""
    import urllib.request

    from service.settings import Settings

    port = port or Settings().port
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=timeout) as r:
            return 0 if r.status == 200 else 1
    except OSError as exc:
        print(f"densitrack healthcheck: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

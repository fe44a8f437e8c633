"""The ``zenloc`` console script: the CLI, or one clear line when the service's extra is missing."""

from __future__ import annotations

import sys


def main() -> None:
    try:
        from service.cli import app  # noqa: PLC0415
    except ModuleNotFoundError as exc:  # a robot-only install: pip install zenloc
        print(f"zenloc: error: the service and its command line need the 'service' extra ({exc.name} is "
              "missing): pip install 'zenloc[service]'", file=sys.stderr)
        raise SystemExit(2) from None
    app(prog_name="zenloc")

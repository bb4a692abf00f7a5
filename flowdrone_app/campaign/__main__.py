"""``python -m flowdrone_app.campaign campaign FILE --out DIR`` / ``... report DIR``: the same commands as
``flowdrone campaign`` and ``flowdrone report``, usable before they are wired into ``flowdrone``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from flowdrone_app.campaign.cli import add_campaign_parsers
from flowdrone_app.config.loader import ConfigError


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flowdrone_app.campaign")
    add_campaign_parsers(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(f"flowdrone: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("flowdrone: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

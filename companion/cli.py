"""``companion`` command line. Its subcommands arrive with their issues; until then it says so and exits 2."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    sys.stderr.write("companion: no subcommands yet (see the project's open issues)\n")
    return 2


if __name__ == "__main__":
    sys.exit(main())

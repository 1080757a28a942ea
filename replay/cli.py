"""``insreplay``: replay integration schemes on a flight log.

Not built yet: the readers, both schemes and the report come in later issues. This placeholder
says so and exits with status 2, so that scripts cannot mistake it for a result.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] in ("-h", "--help"):
        print(
            "usage: insreplay LOG [options]\n\nThe replay engine is not built yet; use "
            "inssynth to write simulated logs."
        )
        return 0
    print(
        "insreplay: the replay engine is not built yet (only inssynth works in this version)",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(main())

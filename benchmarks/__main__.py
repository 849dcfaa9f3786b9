"""``python -m benchmarks [codec|render|accuracy|scaling|entropy|blender|all] [ARGS]``.

Runs one benchmark suite (or all) and writes its report under results/.  ``--quick``
is a small configuration that finishes in minutes; without it the full figures are
produced.  Each suite's own ``--help`` lists its parts.
"""

from __future__ import annotations

import sys

SUITES = ("codec", "render", "accuracy", "scaling", "entropy", "blender")


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    which = args.pop(0) if args and args[0] in (*SUITES, "all") else "all"
    names = SUITES if which == "all" else (which,)
    status = 0
    for name in names:
        mod = __import__(f"benchmarks.bench_{name}", fromlist=["main"])
        print(f"== {name} ==", flush=True)
        status |= int(mod.main(args) or 0)
    return status


if __name__ == "__main__":
    sys.exit(main())

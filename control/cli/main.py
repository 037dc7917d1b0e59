"""``metatwin`` command-line interface: one parser, subcommands registered by their modules.

Every :class:`~metatwin.core.errors.MetatwinError` becomes a one-line message on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from metatwin.core.errors import MetatwinError

Register = Callable[[argparse._SubParsersAction], None]


def _registrars() -> list[Register]:
    from metatwin.control.cli import identify, rig, run, sweep, twin, vision

    return [twin.register, vision.register, run.register, rig.register, sweep.register, identify.register]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        print(f"metatwin: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="metatwin", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for register in _registrars():
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except MetatwinError as exc:
        print(f"metatwin: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("metatwin: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())

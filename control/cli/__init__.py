"""The ``metatwin`` command line: thin commands over the library's typed calls.

:mod:`.main` holds the parser and the error handling; each other module registers the subcommands
of one area (``twin``: settle, response, network, export, bench twin; ``vision``: calibrate,
measure, bench vision; ``run``: run, bench control; ``rig``: rig serve, rig status, bench rig).
"""

from metatwin.control.cli.main import build_parser, main

__all__ = ["build_parser", "main"]

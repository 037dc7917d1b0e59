"""``python -m metatwin.control.cli``: the same as the ``metatwin`` command."""

from metatwin.control.cli.main import main

raise SystemExit(main())

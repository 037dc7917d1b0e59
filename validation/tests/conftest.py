"""The test set-up of ``tests/conftest.py`` (headless rendering, the checkout's ``validation``
package loaded by its path), for the validation tests too."""

import runpy
from pathlib import Path

runpy.run_path(str(Path(__file__).resolve().parents[2] / "tests" / "conftest.py"))

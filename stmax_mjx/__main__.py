"""``python -m stmax_mjx ...``: the ``stmax`` program, for an environment whose PATH lacks the console
script (the package on PYTHONPATH, not installed)."""

import sys

from stmax_mjx.cli import entry

if __name__ == "__main__":
    sys.exit(entry())

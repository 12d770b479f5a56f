"""``python -m photoreg``: the same command line as the ``photoreg`` script."""

import sys

from photoreg.cli import main

if __name__ == "__main__":
    sys.exit(main())

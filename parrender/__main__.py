"""``python -m parrender``: the ``parrender`` command line (``parrender.cli``)."""

import sys

from parrender.cli import main

if __name__ == "__main__":
    sys.exit(main())

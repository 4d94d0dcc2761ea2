"""`python -m errxfer`: the command line, as the `errxfer` script."""

import sys

from errxfer.services.cli import main

if __name__ == "__main__":
    sys.exit(main())

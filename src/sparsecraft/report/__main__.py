"""``python -m sparsecraft.report``: runs the report command (:func:`sparsecraft.report.main`)."""

import sys

from sparsecraft.report import main

if __name__ == "__main__":
    sys.exit(main())

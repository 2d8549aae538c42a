"""Child-process entry of the pycolmap steps: ``python -m orchard_yield.photogrammetry.worker STEP ARGS RESULT``.

A module of its own so that running it does not re-import the step module that the package already
imported (runpy warns about that)."""

from __future__ import annotations

import sys

from orchard_yield.photogrammetry.sfm import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

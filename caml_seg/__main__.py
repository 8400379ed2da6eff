"""``python -m caml_seg ...`` (and ``torchrun -m caml_seg ...``) runs the CLI."""

import sys

from caml_seg.cli import main

sys.exit(main())

"""`python -m simeval` is the `simeval` command (so `accelerate launch -m simeval train` works)."""
from __future__ import annotations

import sys

from simeval.app.console import main

sys.exit(main())

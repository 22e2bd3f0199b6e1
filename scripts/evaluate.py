#!/usr/bin/env python
"""Load a trained generator and evaluate it again.

    python scripts/evaluate.py run_dir=DIR [n_test=N] [seed=S] [out_dir=DIR]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from toil.cli import evaluate_main  # noqa: E402
from toil.interrupt import stop_cleanly  # noqa: E402

if __name__ == "__main__":
    with stop_cleanly(anywhere=True):  # nothing to keep part-way: Ctrl-C is one line, exit 130
        evaluate_main(sys.argv[1:])

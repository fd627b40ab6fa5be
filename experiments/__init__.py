"""Entry points, in wings: the ``ems`` command line (``cli``), studies and sweeps (``sweeps``), the paper's
experiments and report (``paper``), statistics, tables and figures (``analysis``), exports (``export``), the
benchmark and warm-up (``speed``); ``training`` is the training layer beneath them."""

import os

# torch's OpenMP threads otherwise spin at the end of each parallel region, on a shared 2-core machine taking the
# core the other thread needs: the general pipeline at 16384 runs ran 10-37x slower, which is why its speed swung
# tenfold between runs (docs/performance.md). Read when torch loads; a user's own choice is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "passive")

"""``python -m piezo_control.identification --bag BAG``: identify a stage from a recorded bag
(one BLAS thread unless ``OPENBLAS_NUM_THREADS`` says otherwise, as the ``identify`` node)."""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy loads

from piezo_control.identification.pipeline import cli  # noqa: E402

sys.exit(cli())

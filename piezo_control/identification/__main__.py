"""``python -m piezo_control.identification --bag BAG``: identify a stage from a recorded bag."""

import sys

from piezo_control.identification.pipeline import cli

sys.exit(cli())

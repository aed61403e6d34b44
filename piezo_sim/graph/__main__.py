"""``python -m piezo_sim.graph``: the graph runner's command line (``runner.main``)."""
import sys

from piezo_sim.graph.runner import main

sys.exit(main())

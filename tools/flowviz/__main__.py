"""`python -m tools.flowviz`: the flow visualizer's command line (tools.flowviz.cli)."""
import sys

from .cli import main

sys.exit(main())

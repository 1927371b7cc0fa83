"""The command line: the one composition root, where the app, the simulator and the analysis tools meet."""

from offboard.cli.main import main

__all__ = ["main"]

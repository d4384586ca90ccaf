"""agentic-exec: execution-time supervision for frozen robot-manipulation policies."""

__version__ = "0.1.0"

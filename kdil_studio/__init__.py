"""kdil-studio: Knowledge-Driven Imitation Learning as an annotation and debugging tool."""

__version__ = "0.1.0"

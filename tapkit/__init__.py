"""tapkit: track any point through surgical video."""

__version__ = "0.1.0"

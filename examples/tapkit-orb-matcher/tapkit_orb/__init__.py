"""tapkit-orb-matcher: an ORB long-range matcher for tapkit (example plugin)."""

__version__ = "0.1.0"

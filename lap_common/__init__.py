"""LAP: Learning, Adaptation and Production.

Learning from demonstration for industrial robots, with a human in the loop.
"""

__version__ = "0.1.0"

"""robotd: the daemon a Turtlebot2 runs to map a scene with its peers (see README.md)."""

__version__ = "0.1.0"

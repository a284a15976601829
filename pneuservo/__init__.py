"""pneuservo: dynamic surface control of a pneumatic cylinder position servo."""

__version__ = "0.1.0"

"""Rock-breaker edge service: sees the grizzly, plans the strikes, tells the boom."""

__version__ = "0.1.0"

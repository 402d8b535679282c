"""The package version (a leaf module: code that reports it imports no other part)."""

__version__ = "0.1.0"

"""The package version (its own module, so the package's parts can name it without
importing the package root)."""

__version__ = "0.1.0"

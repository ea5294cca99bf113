from r2se.version import __version__

__all__ = ["__version__"]

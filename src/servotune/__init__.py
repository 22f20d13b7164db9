"""servotune: from measured data to a running, verified servo controller."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("servotune")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

__all__ = ["__version__"]

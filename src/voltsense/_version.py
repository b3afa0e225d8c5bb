"""Version of the installed voltsense package."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("voltsense")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

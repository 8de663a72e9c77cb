"""slam-app: RGB-D SLAM on Open3D with hierarchical topological loop closure."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("slam-app")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

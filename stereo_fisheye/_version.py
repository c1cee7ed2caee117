"""The package version (one place; ``stereo_fisheye.__version__`` re-exports it)."""

__version__ = "0.1.0"

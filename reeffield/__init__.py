"""reeffield — dive video to semantic 3D reef maps, offline, on a laptop CPU.

The runtime never imports torch; training and conversion live in ``export/``.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]

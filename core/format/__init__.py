"""On-disk formats of compressed volumes.

Map
---
``cvrfile``  the ``.cvr`` file: a versioned, indexed, checksummed container for a
             ``CompressedVolume`` (its layout is specified in the module docstring)
"""

from .cvrfile import read, read_header, verify, write

__all__ = ["read", "read_header", "verify", "write"]

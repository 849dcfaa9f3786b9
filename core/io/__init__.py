"""Volume file readers: every supported format becomes a :class:`core.volume.Volume`.

Map
---
``formats``  ``read(path)``: dispatch by extension to the npy, raw, NRRD (attached and
             detached), NIfTI, MRC and TIFF readers; each decompression is bounded by the size
             the header declares, and every file is checked to be a regular file first
"""

from .formats import read

__all__ = ["read"]

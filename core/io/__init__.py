"""Volume file readers: every supported format becomes a :class:`core.volume.Volume`.

Map
---
``formats``  ``read(path)``: dispatch by extension (or a TIFF stack for a folder / glob
             pattern), the format table (``describe_formats``) and the public names
``common``   what every reader shares: voxel, dtype and memory checks, ``_Parsed`` and
             ``_finish``, optional library imports, one-line errors, natural sort
``npy``      ``.npy``: header checked against the file, then memory-mapped
``raw``      headerless ``.raw``/``.bin``/``.dat``: caller's shape and dtype, exact size
``nrrd``     NRRD attached and detached, multi-file ``data file`` lists and ranges; raw,
             ascii, gzip, bzip2 read no further than the header declares
``nifti``    NIfTI-1/2 ``.nii``, bounded ``.nii.gz`` and ``.hdr``/``.img`` pairs
``mrc``      MRC/CCP4, ``.gz``/``.bz2`` through a bounded stream
``tiff``     TIFF single, OME and ImageJ files, and stacks of 2-D slices; loops and
             oversized strips refused
"""

from .formats import read

__all__ = ["read"]

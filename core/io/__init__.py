"""Volume file readers: every supported format becomes a :class:`core.volume.Volume`.

Map
---
``formats``  ``read(path)``: dispatch by extension (a Zarr store or a TIFF stack for a
             folder, a TIFF stack for a glob pattern), the format table
             (``describe_formats``) and the public names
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
``vtk_legacy``  legacy ``.vtk`` STRUCTURED_POINTS (ASCII/BINARY), one scalar array;
             the VTK geometry the XML reader shares
``vtk_xml``  ``.vti`` ImageData: expat fed in pieces, ascii/base64/appended data,
             zlib blocks inflated no further than declared
``text``     numbers written as text (NRRD/VTK ascii data), parsed a piece at a time
``chunks``   Zarr/HDF5 chunk bounds: each chunk's decoded size checked before decoding
``zarr_store``  Zarr v2/v3 and OME-Zarr stores (optional ``zarr``), read a chunk row at
             a time
``hdf5``     HDF5 datasets (optional ``h5py``): named or the only 3-D one, mapped when
             contiguous
"""

from .formats import read

__all__ = ["read"]

"""CVR core: compressed-domain volume rendering in pure NumPy (never imports Blender).

Array-index convention: voxel ``a[i0, i1, i2]`` is centred at ``(i0, i1, i2)``; every
geometry in the core is in that frame.  Data flows one way through the subpackages::

    io  ──► Volume ──► codec ──► CompressedVolume ──► format (.cvr file)
                                      │
                                      └──► render ──► RGBA + depth ──► image (EXR, PNG)

Map
---
``volume``   the in-memory volume (float32 array, spacing, origin) and ``as_volume``
``errors``   ``CvrError`` and its subclasses: one per kind of problem a user can fix
``files``    atomic writes (``files.atomic``) and the guards every read and write passes
             (``files.guards``: regular files only, bounded sizes, bounded JSON)
``io``       volume file readers (npy, raw, NRRD, NIfTI, MRC, TIFF, VTK, Zarr, HDF5)
             -> ``Volume``
``codec``    the subcube transform codec: transform, quantization, zig-zag, run-length and
             Huffman coding; ``codec.encode`` and ``codec.decode`` do whole volumes
``format``   the ``.cvr`` container (``format.cvrfile``)
``render``   rendering straight from the coefficients: cameras, Fourier projection,
             compositing, shear-warp and perspective paths, the reference ray caster
``image``    OpenEXR (the OpenEXR package, or pure NumPy inside Blender) and PNG output
``workers``  the worker-thread count (``threads=``, ``CVR_THREADS``) and the shared pool
``cli``      ``python -m core encode|decode|info|render``
"""

__version__ = "0.1.0"

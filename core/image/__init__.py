"""Image files the renderer writes.

Map
---
``exr``  multilayer OpenEXR (RGBA, depth, ``cvr.*`` attributes) through the OpenEXR package
``png``  8-bit RGBA previews written with zlib + struct only
"""

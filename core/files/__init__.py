"""Files the core writes and reads: never a partial file, never anything but a regular file.

Map
---
``atomic``   ``atomic_write(path, write_fn)``: write to a temporary beside the target, fsync,
             rename over it; stale temporaries of the same naming are cleaned up
``guards``   ``regular_input``, ``read_bounded``, ``output_target``, ``distinct_outputs`` and
             ``loads_json``: the checks every path and every untrusted header passes first
"""

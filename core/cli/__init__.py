"""The command line: ``python -m core encode|decode|info|render`` (installed as ``cvr``).

Map
---
``commands``        the argument parser, ``main()``, and the encode, decode and info commands
``render_command``  the render command: a ``.cvr`` to a self-describing EXR (+ PNG preview)
"""

from .commands import main

__all__ = ["main"]

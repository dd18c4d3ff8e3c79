"""python-can and cantools as the rig's processes import them: without python-can's MF4 module's asammdf.

`import can` (and `import cantools`, whose tester imports python-can) imports `can.io.mf4`, which imports asammdf (and with it pandas and canmatrix) whenever asammdf is
installed. The rig records raw CAN only as BLF, ASC, TRC or LOG (`runtime.signal_recording.RAW_CAN_SUFFIXES`)
and writes its signal MF4 with asammdf directly, so python-can's MF4 reader and writer are never used here;
importing python-can with asammdf hidden leaves them out (they raise if used) and spares the supervisor, the
loop and the virtual actuator process that import each (docs/performance.md, the rig's start-up). asammdf is
hidden only while python-can is imported: a later `import asammdf` (the signal recorder) loads it as usual.
Import both from here (`from runtime.python_can import can, cantools`); where python-can is already imported
(a test, a tool), that import is used as it is.
"""

from __future__ import annotations

import sys

_HIDE = "can" not in sys.modules and "asammdf" not in sys.modules
if _HIDE:
    sys.modules["asammdf"] = None  # type: ignore[assignment] (the import system's "not installed")
try:
    import can
    import cantools
finally:
    if _HIDE:
        del sys.modules["asammdf"]

__all__ = ["can", "cantools"]

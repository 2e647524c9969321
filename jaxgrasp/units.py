"""Units of jaxgrasp: lengths in inches (the paper's unit), angles in radians.

MuJoCo works in metres; :mod:`jaxgrasp.physics` converts with these constants when it writes
MJCF text and when it reads MuJoCo quantities back.
"""

from __future__ import annotations

__all__ = ["METRES_PER_INCH", "INCHES_PER_METRE"]

#: Metres per inch (exact by definition).
METRES_PER_INCH = 0.0254
#: Inches per metre.
INCHES_PER_METRE = 1.0 / METRES_PER_INCH

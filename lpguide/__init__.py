"""lpguide: the ultrasound-guided lumbar puncture pipeline and its hardware interfaces.

This package is the real pipeline. It never imports :mod:`sim` (the digital twin), so nothing here
can peek at ground truth; ``tests/test_layout.py`` checks that.
"""

__version__ = "0.1.0"

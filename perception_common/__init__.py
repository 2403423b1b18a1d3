"""Pieces every side of the fleet shares: box geometry, labelled samples and their file
formats, the Zenoh configuration that obeys the loopback rule, the key space, the wire format
and the detection metrics.

Import direction: every other package may import this one; this one imports none of them.
"""

# Class ids used everywhere. Model heads that include background put it at index 0 and shift
# these by one (see `r2snet.model`).
CLASS_NAMES = ("closed", "open")
NUM_CLASSES = len(CLASS_NAMES)

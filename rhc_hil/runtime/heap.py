"""The start-up heap, kept out of the garbage collector's way once a process is ready.

A process of this rig holds tens of thousands of objects from its start-up (numpy, scipy,
OSQP's problem, the DBC, Zenoh, python-can) that live until it ends. Python's collector
walks all of them at every full collection: 27-32 ms here for a controller's 55 000
objects, which lands inside a control period at a time nobody chose. Frozen, they are no
longer walked, and a full collection takes well under 1 ms."""

from __future__ import annotations

import gc


def freeze_start_up_heap() -> int:
    """Collect what start-up left behind, then move every object still alive into the
    collector's permanent generation; returns how many were frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()

"""Pure fusion core: clock alignment, per-stylus trackers and the ONNX cells.

Nothing in this package imports asyncio, sockets or torch, or reads a clock:
every function is given the time it needs.
"""

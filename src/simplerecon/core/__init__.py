"""The bottom layer: geometry, image operations, atomic I/O, mesh utilities, caches, errors, native kernels.

Nothing here imports from the rest of the package; every other layer may import from here.
"""

"""Compiled kernels of the hot loops (numba, through :mod:`cfu.jit`), one module per loop.

Each kernel has a numpy reference elsewhere in :mod:`cfu` (named in its module's docstring) that the
tests compare it with; callers choose the kernel only when :func:`cfu.jit.enabled`.
"""

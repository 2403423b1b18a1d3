"""Process-wide helpers for entry points only: clean stop on signals (``signals``) and allocator
settings (``malloc``); and ``rng``, which keeps a library function's torch seed to its own call."""

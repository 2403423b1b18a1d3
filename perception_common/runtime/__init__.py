"""Process-wide helpers for entry points only: clean stop on signals (``signals``) and allocator
settings (``malloc``); ``rng``, which keeps a library function's torch seed to its own call; and
``child_processes``, through which every process the project starts is started (it dies with
its parent)."""

"""Process-wide helpers for entry points only: clean stop on signals (``signals``) and allocator
settings (``malloc``)."""

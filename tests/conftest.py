"""Shared pytest configuration.

Compiled functions are expensive on CPU (MJX compiles take 20-30 s), so tests share them through
session-scoped fixtures defined next to the tests that use them.
"""
import os

# Keep JAX on the CPU in tests and make XLA use the few cores it has without oversubscription.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

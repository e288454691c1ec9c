"""Hyperelastic materials: energy density / stress / stiffness triads of F.

``NeoHookean`` (plain, ln J; fails on inverted elements) and
``InvertibleNeoHookean`` (Irving 2004 / Teran 2005 style extrapolation below a
compression threshold, PSD-projected diagonal-space stiffness).
"""
from .neohookean import InvertedElementError, InvertibleNeoHookean, NeoHookean

__all__ = ["NeoHookean", "InvertibleNeoHookean", "InvertedElementError"]

"""Differentiable XPBD cloth simulation against an MJX rigid world."""

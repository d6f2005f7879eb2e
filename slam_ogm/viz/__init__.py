"""Figures (matplotlib, no screen needed)."""

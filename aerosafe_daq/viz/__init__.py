"""Figures (matplotlib) and Rerun recordings; both optional extras."""

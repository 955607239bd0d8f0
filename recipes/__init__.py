"""Recipes: one script per benchmark, run as modules from the repo root (``python -m recipes.<name>``)."""

"""Metrics (one definition each), cohort tables, plots, reports."""

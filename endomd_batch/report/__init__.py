"""The self-contained HTML report of a cohort (no scripts, no CDN: opens offline)."""

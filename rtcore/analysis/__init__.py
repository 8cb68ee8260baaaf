"""Figures and plots computed from per-cycle records (a live run's trace and a log give the
same numbers)."""

"""Figures saved beside reports (matplotlib, Agg backend, imported lazily)."""

"""Bridges to external toolkits, each imported only when used.

* :mod:`stabledrive.integrations.navsim`: a NAVSIM devkit planning agent for a stabledrive
  checkpoint, and the pure frame conversions it relies on (NAVSIM itself is imported only when
  the agent class is requested).
"""

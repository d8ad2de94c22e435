"""Training-only code of the camera front end (matching, losses, the perception stage).

Nothing in ``stabledrive.models`` imports it. Submodules are imported explicitly.
"""

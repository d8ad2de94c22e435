"""Training-only code of the SparseDrive modules (losses); nothing in models/ imports it."""

"""SparseDrive, module for module in pure PyTorch."""

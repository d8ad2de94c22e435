"""Import stand-in for the CUDA-only ``flash_attn`` package (own code, names only).

SparseDrive's ``models/attention.py`` imports these names at module load; the golden script replaces
upstream's ``FlashAttention.forward`` by exact fp32 attention, so none of them is ever called.
"""

"""Stand-in for ``flash_attn.flash_attn_interface``: the kernel name, never called."""

from typing import Any


def flash_attn_varlen_kvpacked_func(*args: Any, **kwargs: Any) -> Any:
    """Refuse: the flash-attn CUDA kernel is not available in this environment."""
    raise NotImplementedError("flash-attn stand-in: the CUDA kernel is not available")


flash_attn_unpadded_kvpacked_func = flash_attn_varlen_kvpacked_func

"""Stand-in for ``flash_attn.bert_padding``: the helper names, never called."""

from typing import Any


def unpad_input(*args: Any, **kwargs: Any) -> Any:
    """Refuse: only used with a key padding mask, which the SparseDrive configs never pass."""
    raise NotImplementedError("flash-attn stand-in: unpad_input is not available")


pad_input = unpad_input
index_first_axis = unpad_input

"""Deprecated alias of `stabledrive.navsim.agent`, kept so existing NAVSIM agent configs
(``_target_: stabledrive.integrations.navsim.StableDriveAgent``) keep working."""

from typing import Any

from stabledrive.navsim import agent as _agent


def __getattr__(name: str) -> Any:
    return getattr(_agent, name)

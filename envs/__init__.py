"""Environments for kdpp-jax: the N-DOF planar arm and the MJX PAM hand (see :mod:`envs.base`)."""

from envs.base import Environment, State

__all__ = ["Environment", "State", "environment_class", "make"]


def make(name: str, **kwargs) -> Environment:
    """Builds an environment by name: ``"arm"`` or ``"hand"``; kwargs go to its constructor."""
    return environment_class(name)(**kwargs)


def environment_class(name: str) -> type:
    """The class that :func:`make` builds for ``name`` (for checking config keys)."""
    if name == "arm":
        from envs.arm import PlanarArm

        return PlanarArm
    if name == "hand":
        from envs.hand import PamHand

        return PamHand
    raise ValueError(f"unknown environment {name!r}; expected 'arm' or 'hand'")

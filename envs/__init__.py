"""MJX task suite for hlps-jax (the Ant mazes arrive with issue #3)."""

__all__: list[str] = []

"""carplan_jax: the CarPLAN motion planner in JAX/Flax."""

__all__: list[str] = []

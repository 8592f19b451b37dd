"""Procedural object categories (mug + coaster, tool + holder, drawer) for the sim world."""

from kdil_studio.sim.objects.base import ObjectInstance
from kdil_studio.sim.objects.registry import get_instance, list_instances, random_instance

__all__ = ["ObjectInstance", "get_instance", "list_instances", "random_instance"]

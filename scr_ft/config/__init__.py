"""Typed, validated configs loaded from YAML."""

from .recipe import DataRecipe, SourceConfig, load_recipe, parse_recipe

__all__ = ["DataRecipe", "SourceConfig", "load_recipe", "parse_recipe"]

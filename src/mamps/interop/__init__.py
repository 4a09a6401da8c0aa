"""Adapters from the car world to other libraries' APIs (optional extras)."""

from mamps.interop.pettingzoo import pettingzoo_env

__all__ = ["pettingzoo_env"]

"""The risk layer: occupancy weights, every measure, objectives and their transformed rewards.

Pure JAX functions of a weighted reward sample (docs/math.md §1-§3); nothing here
knows about environments or policy updates.
"""

from rewardrisk.risk import measures, objectives, occupancy

__all__ = ["measures", "objectives", "occupancy"]

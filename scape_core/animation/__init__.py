"""Animation from marker sequences (mocap): one completion per frame, tracked from the last.
"""

from scape_core.animation.animate import Animation, AnimationSettings, animate

__all__ = [
    "Animation",
    "AnimationSettings",
    "animate",
]

"""Animation from marker sequences (mocap): one completion per frame, tracked from the last.
"""

import lazy_loader

# the public names, each imported from its module on first use (importing one module of the
# package does not import the rest)
__getattr__, __dir__, __all__ = lazy_loader.attach(__name__, submod_attrs={
    "animate": ["Animation", "AnimationSettings", "animate"],
})

"""The synthetic driving world: a steppable traffic simulator that writes NAVSIM-format caches.

See docs/synth.md. Entry points: ``python -m lady.synth`` (write a cache),
``python -m lady.synth.show`` (a scene figure), :func:`generate` and :class:`World`.
"""

from lady.synth.generate import generate
from lady.synth.scenarios import make_route
from lady.synth.world import Collision, EgoControl, EgoPose, Snapshot, StepEvents, World

__all__ = ["generate", "make_route", "World", "EgoControl", "EgoPose", "StepEvents", "Collision", "Snapshot"]

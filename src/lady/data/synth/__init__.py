"""The synthetic driving world: a steppable traffic simulator that writes NAVSIM-format caches.

See docs/synth.md. Entry points: ``python -m lady.data.synth`` (write a cache),
``python -m lady.data.synth.show`` (a scene figure), :func:`generate` and :class:`World`.
"""

from lady.data.synth.generate import generate
from lady.data.synth.scenarios import make_route
from lady.data.synth.world import Collision, EgoControl, EgoPose, Snapshot, StepEvents, World

__all__ = ["generate", "make_route", "World", "EgoControl", "EgoPose", "StepEvents", "Collision", "Snapshot"]

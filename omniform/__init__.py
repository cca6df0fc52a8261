"""omniform: leader-follower formations of unicycle robots with omnidirectional visual servoing.

Subpackages (each a top-level folder of the repository, installed under this namespace):
``omniform.perception``, ``omniform.control``, ``omniform.robots``, ``omniform.world_sim``,
``omniform.deploy``. This package itself is the hub: wire schema, bus and CLI.
"""

__version__ = "0.1.0"

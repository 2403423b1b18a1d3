"""The simulated door world: procedural indoor frames with door ground truth.

- ``fleet.sim.environment``: ``Environment`` (a building's style distributions, as JSON),
  ``load_environment``, ``list_environments``, ``GENERAL_SEGMENTS``, ``TARGET_ENVIRONMENTS``.
- ``fleet.sim.render``: ``render_frame(env, seed) -> Sample``.
- ``fleet.sim.dataset``: ``render_samples``, ``load_or_render`` (on-disk cache),
  ``general_samples``.
See fleet/sim/README.md.
"""

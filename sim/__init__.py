"""Procedural road worlds, a ray-cast spinning lidar and an MCAP writer: drive logs whose complete world is known.

Every world is built from a ``sim.params.WorldParams``: the named styles' fixed presets (``sim.presets``) or a draw
of a random family (``sim.randomise``; see docs/sim-worlds.md). Used by the embedded demo, tests and benchmarks;
never needed by production code paths.
"""

"""Procedural road worlds, a ray-cast spinning lidar and an MCAP writer: drive logs whose complete world is known.

Used by the embedded demo, tests and benchmarks; never needed by production code paths.
"""

"""Composition root for benchmarks and verification: wires the pure planner to the lockstep
simulator.  The only part of ``server`` (with ``cospace.server.cli``) that imports ``sim_backend``;
the planner core and the daemon never do."""

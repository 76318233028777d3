"""Co-simulation pipeline: SUMO traffic with MPC-driven CAVs, then powertrain FMUs for energy."""

__version__ = "0.1.0"

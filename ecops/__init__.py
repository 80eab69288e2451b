"""ECoPS planning library: world model, objective, evolutionary planner, trading protocol.

Pure and deterministic: no sockets, no asyncio, no wall clock, no global random state.
Callers pass time (`now`, seconds) and randomness (`numpy.random.Generator`) in.
"""

__version__ = "0.1.0"

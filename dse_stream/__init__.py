"""dse_stream: live dynamic state estimation of generators from IEEE C37.118 PMU streams.

Layers (imports point down only):

- ``dse_stream.c37118``: the sans-IO protocol core (bytes in, typed frames out) and its asyncio transports.
- ``dse_stream.estimation``: the numerical core (generator model, filters, noise); pure functions over numpy.
- ``dse_stream.service``: the estimator daemon, which wires the two together and owns all I/O and time.
"""

__version__ = "0.1.0"

"""pmu_emulator: the WSCC 9-bus system simulated and streamed as a real-time IEEE C37.118 PMU.

It stands in for the paper's RTDS with its GTNET card. It imports ``dse_stream`` (the protocol for every byte
on the wire, the machine model, the filters for the reproduction); ``dse_stream`` never imports it.
"""

__version__ = "0.1.0"

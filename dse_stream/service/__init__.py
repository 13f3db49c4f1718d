"""The estimator daemon (`dse-stream run`): floor 2, wires the protocol layer to the estimation core.

- ``config``    TOML and flags -> checked dataclasses; binding to a stream's configuration frame
- ``pipeline``  pure: data frame + bound config -> measurements -> noise -> filters -> estimate records
- ``metrics``   Prometheus metrics on their own registry
- ``sinks``     the bounded worker thread and the CSV/Parquet estimate writer
- ``viewer``    the Rerun dashboard, fed from a worker thread
- ``summary``   the live terminal line
- ``daemon``    asyncio: owns all I/O and time
- ``run_cmd``   the ``run`` subcommand of ``dse-stream``
"""

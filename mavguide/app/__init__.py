"""The only I/O of the package: the asyncio service, the recorder, the command line, the demo
and the benchmark."""

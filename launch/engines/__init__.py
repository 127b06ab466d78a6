"""The engines: in-process, the processes launcher and its sim-server process, the reference, the router."""

"""The deployment: one description of which services run, with which command and port
(`topology.py`), run as local processes by `agentic-exec up` (`up.py`) and written out as
docker-compose.yml. It starts every service and probes their health, so it sits at the top with
the experiment drivers, above the trainer, the simulation workers and the services it starts."""

"""HyperEyes Serve's public API models, for its services and its clients alike: the
gateway's `/v1/ask` and `/v1/runs` (`v1`), a run's request, trajectory and result
(`runs`), and the typed events a run emits (`events`). A client (`hypereyes eval`, the
CLI) installs this and pydantic, not the services."""

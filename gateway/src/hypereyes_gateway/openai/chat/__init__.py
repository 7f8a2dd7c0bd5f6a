"""OpenAI's chat completions, served from a run: the request (`protocol`), the completion
and its chunks made from the run's events (`serving`), and the HTTP glue (`router`)."""

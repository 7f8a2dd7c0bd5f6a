"""OpenAI's Responses API, served from runs: the request and the objects (`protocol`), a
response and its events made from the run's (`serving`), and the HTTP glue (`router`)."""

"""The gateway's own API, one router per resource: `/v1/ask`, `/v1/runs/…`, health."""

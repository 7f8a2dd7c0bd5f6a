"""`hypereyes eval`: a benchmark through a deployment's public API, judged, reported with CAS."""

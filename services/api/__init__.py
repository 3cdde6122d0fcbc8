"""The farm HTTP API (FastAPI). Never imports torch or worker code."""

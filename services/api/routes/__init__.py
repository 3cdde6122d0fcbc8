"""API routers: health, metrics, scenes, jobs, artifacts."""

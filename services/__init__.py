"""Farm services: the HTTP API and the trainer (they import lens_core, never the reverse)."""

"""The farm's tasks, one module per pipeline step; each is a thin adapter from a job id to one lens_core call."""

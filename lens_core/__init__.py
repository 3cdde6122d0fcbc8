"""LENS farm core: scenes, cameras, NeRF-W, LENS virtual cameras and CoordiNet.

`lens_core` imports no Celery, FastAPI or database code; services and workers import
it, never the other way round (DESIGN.md).
"""

__version__ = "0.1.0"

"""The trainer service: a separate worker on the `train` queue that fits CoordiNet on a finished dataset.

It streams the real scene and the synthetic datasets from object storage (`datasets.py`), trains and evaluates
the regressor with lens_core (`tasks.py`), and stores the model, metrics and plots as job artifacts. Entry
points: `lens trainer` and `python -m workers.trainer`.
"""

"""Pictures of results, torch-free (numpy, Pillow and matplotlib's Agg canvas), and the project's one PNG encoder.

A leaf shared by the science core (`lens_core`), the workers and the farm's command-line client (`lens_client.cli`):
it imports none of the project's other packages (tests/test_layers.py), so the client can draw what the core draws.

- png: images and matplotlib figures as PNG bytes or files (`png_bytes`, `save_png`, `figure_png`, `to_uint8`);
- ratio_plot: the test error against the synthetic ratio of several runs (`plot_error_vs_ratio`, `ratio_rows`).
"""

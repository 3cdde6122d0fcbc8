"""NeRF-W (Martin-Brualla et al. 2021) for LENS: train on any Scene, checkpoint safely, render any pose.

One role per module (import them directly; this package imports nothing heavy itself, so
`lens --help` stays fast):
- config: NerfConfig and its sections, presets "paper" (nerf_pl defaults) and "fast"/"cpu".
- encoding: positional (nerf_pl layout) and hash-grid encodings.
- field: NerfWField (static density/colour, appearance, transient head with beta).
- rays, sampling: RayBatch, RaySamples, stratified and hierarchical importance sampling.
- rendering: opacities, transmittance, NeRF-W compositing weights.
- occupancy: OccupancyGrid (update from sigma_fn, marching with empty-space skipping).
- model: NerfW (coarse + fine fields, embeddings, grid) -> RenderOutput.
- loss: the NeRF-W loss (eq. 13) and PSNR.
- bounds: SceneBounds (normalisation, near/far, grid box) fitted to a scene.
- train: Trainer / train_nerf (batches, checkpoints, resume, held-out PSNR).
- checkpoint: safetensors + JSON checkpoints; nerf_pl: import of nerf_pl Lightning checkpoints.
- view_renderer: NerfRenderer / render_views (static scene, any appearance mix), scene_sigma_fn.
"""

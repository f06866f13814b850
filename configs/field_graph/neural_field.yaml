# Experiment D at the seed's field size (latent 128, width 256, depth 6, skip at layer 3): GPU.
field: {latent_dim: 128, width: 256, depth: 6, pos_frequencies: 6, dir_frequencies: 4, num_classes: 32}
steps: 20000
log_every: 500
near_points: 4096
uniform_points: 1024
surface_points: 1024
interior_points: 512
learning_rate: 0.001
slice_resolution: 128
volume_resolution: 64
eval_surface_points: 4096
# pass criteria: the defaults (2 mm surface-band MAE, 5 % material error); not yet run on a GPU
max_sdf_mae_mm: 2.0
max_material_rel_err: 0.05

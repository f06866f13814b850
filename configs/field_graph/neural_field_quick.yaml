# CI-sized experiment D: a small field (width 64, depth 3) on the three objects, CPU in < 1 min.
field: {latent_dim: 16, width: 64, depth: 3, pos_frequencies: 4, dir_frequencies: 2, num_classes: 4}
steps: 600
log_every: 100
near_points: 256
uniform_points: 64
surface_points: 64
interior_points: 64
learning_rate: 0.003
slice_resolution: 48
volume_resolution: 24
eval_surface_points: 256
# a 3-layer field on a 600-step budget: looser pass criteria than the full preset's 2 mm / 5 %
max_sdf_mae_mm: 4.0
max_material_rel_err: 0.1

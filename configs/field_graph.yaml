# The three-model field-graph pipeline at the seed's sizes (seed 000, Section 7), for one GPU:
# 256x256 RGB from the three named cameras, up to 8 objects and 8 slots, z_i 128, slot dim 128,
# edges 32, vectorizer hidden 256 -> s 512, cross-encoder embed 512 / text 256 (2 layers, 4 heads),
# belief field 256 x 6; 50K / 100K / 50K / 100K steps (the seed's ~24 h schedule). Every scene is
# settled in MJX (contacts from the solver). `schedule=end_to_end` (or `both`) runs the Section 10
# schedule on the same number of optimiser steps. CPU-sized: configs/field_graph_quick.yaml.
task: field_graph
schedule: staged
scenes: {max_objects: 8, image_size: 256, labels: mjx, settle_steps: 60}
encoder: {image_size: 256, n_slots: 8, slot_dim: 128, latent_dim: 128}
field: {width: 256, depth: 6}
vectorizer: {hidden: 256, output_dim: 512, physics_input: measured, hard_negatives: true}
cross: {embed_dim: 512, text_dim: 256, text_heads: 4, text_layers: 2, text_ff: 512, fuse_heads: 8}
train:
  batch_size: 32
  phase1: {steps: 50000, lr: 3.0e-4, log_every: 100, eval_every: 5000, checkpoint_every: 2500}
  phase2: {steps: 100000, lr: 3.0e-4, log_every: 100, eval_every: 10000, checkpoint_every: 2500}
  phase3a: {steps: 50000, lr: 1.0e-4, log_every: 100, eval_every: 5000, checkpoint_every: 2500}
  phase3b: {steps: 100000, lr: 3.0e-4, log_every: 100, eval_every: 10000, checkpoint_every: 2500}
end_to_end: {warmup_lr: 3.0e-5, lr: 3.0e-4, refine_lr: 1.0e-4, log_every: 100, eval_every: 10000, checkpoint_every: 2500}
eval: {scenes: 512}
